import numpy as np
import pytest

from coalenv import DesignOptions, PlatoonConfig
from coalenv.gains import GainTable, GainTableError, cache_dir, cache_path, design_gains

SMALL = PlatoonConfig(n_cars=2)
SERIAL = DesignOptions(processes=1)


def test_shipped_table_is_used_for_the_paper(paper_table):
    t = design_gains(PlatoonConfig.paper())
    assert t.source == "shipped" and len(t) == 8 and not t.dropped
    for m, g in t.items():
        np.testing.assert_array_equal(g.P, paper_table[m].P)
        assert g.P.shape == (28, 28) and g.Kx.shape == (4, 12) and g.L.shape == (12, 8)
        assert 0 < g.beta < 1 and g.sigma >= 0
        assert set(g.status) == {"controller", "observer", "analysis"}


def test_save_load_roundtrip(tmp_path, paper_table):
    p = paper_table.save(tmp_path / "t.npz")
    t = GainTable.load(p, PlatoonConfig.paper())
    assert t.fingerprint == paper_table.fingerprint
    for m, g in t.items():
        for name in ("Kx", "Ku", "L", "P", "Pz"):
            np.testing.assert_array_equal(getattr(g, name), getattr(paper_table[m], name))
        assert g.beta == paper_table[m].beta and g.margins == paper_table[m].margins


def test_load_rejects_other_config(tmp_path, paper_table):
    p = paper_table.save(tmp_path / "t.npz")
    with pytest.raises(GainTableError, match="made for another config"):
        GainTable.load(p, PlatoonConfig(tau=0.2))
    with pytest.raises(GainTableError, match="made for another config"):
        GainTable.load(p, PlatoonConfig.paper(), DesignOptions(scale=10.0))


def test_load_rejects_corrupt_and_truncated(tmp_path, paper_table):
    p = paper_table.save(tmp_path / "t.npz")
    data = p.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(GainTableError, match="corrupt or truncated"):
        GainTable.load(tmp_path / "trunc.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip file at all")
    with pytest.raises(GainTableError, match="corrupt or truncated"):
        GainTable.load(tmp_path / "junk.npz")
    with pytest.raises(GainTableError, match="no such"):
        GainTable.load(tmp_path / "missing.npz")


def test_load_reverifies_tampered_gains(tmp_path, paper_table):
    import dataclasses

    bad = dataclasses.replace(paper_table[3], Kx=paper_table[3].Kx * 1.1)
    t = GainTable(paper_table.config, paper_table.options, {**paper_table.gains, 3: bad})
    p = t.save(tmp_path / "tampered.npz")
    with pytest.raises(GainTableError, match="topology 3 fails verification"):
        GainTable.load(p)


def test_cache_is_written_reused_and_rebuilt_when_corrupt(tmp_path):
    t1 = design_gains(SMALL, SERIAL)
    assert t1.source == "designed"
    path = cache_path(SMALL, SERIAL)
    assert path.exists() and path.parent == cache_dir() == tmp_path / "cache"
    t2 = design_gains(SMALL, SERIAL)
    assert t2.source == "cache"
    np.testing.assert_array_equal(t1[1].P, t2[1].P)
    path.write_bytes(b"garbage")
    with pytest.warns(UserWarning, match="rebuilding the cached gain table"):
        t3 = design_gains(SMALL, SERIAL)
    assert t3.source == "designed"
    assert GainTable.load(path, SMALL).source == str(path)


def test_getitem_names_dropped_topologies(paper_table):
    t = GainTable(paper_table.config, paper_table.options, dict(paper_table.gains), {})
    del t.gains[2]
    t.dropped[2] = "observer: solver status PrimalInfeasible"
    with pytest.raises(KeyError, match="PrimalInfeasible"):
        t[2]
    assert 2 not in t and 3 in t
    assert "DROPPED: observer: solver status PrimalInfeasible" in t.report()

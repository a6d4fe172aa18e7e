"""The level-by-level branch and bound over one episode's schedules (see the package's docstring)."""

from __future__ import annotations

import math

import numpy as np

from ..switching import budget_allows_batch
from .model import form_value
from .results import ROUNDOFF

#: Rows of one batched expansion (children = rows x topologies), to bound memory.
_CHUNK_CHILDREN = 1 << 16


def _split(lb: np.ndarray, best: float, shrink: float) -> tuple[np.ndarray, float]:
    """Nodes to keep (``lb · shrink < best``) and the least bound of those dropped without proof."""
    keep = lb * shrink < best
    drop = ~keep & (lb < best)
    return keep, (float(lb[drop].min()) if np.any(drop) else math.inf)


class Search:
    """The level-by-level branch and bound of one episode (see the module docstring)."""

    def __init__(self, model, ep, xi0, rho0, budget, rule, r_tol_sign: float) -> None:
        self.m = model
        self.ep = ep
        self.xi0 = xi0
        self.rho0 = rho0
        self.budget = budget
        self.rule = rule
        self.sign = r_tol_sign  # -1: loose (a superset, for the bound); +1: strict (feasible for sure)
        cfg = model.config
        self.nx, self.nu = cfg.n_x, cfg.n_u
        self._r_cache: dict[tuple[bytes, float], np.ndarray] = {}
        self.r0 = None
        self.cap = None
        if budget is not None:
            r = self._r(xi0[None], np.array([rho0]))[0]
            self.r0 = float(r[model.i_full])
            if math.isinf(budget):
                self.cap = math.inf
            else:
                self.cap = budget * self.r0 + self.sign * -ROUNDOFF * max(self.r0, 1.0)

    def _r(self, x: np.ndarray, rho: np.ndarray) -> np.ndarray:
        """``r`` of every topology at each state (kept per exact state: the widening passes meet
        the same nodes again)."""
        nx, nu = self.nx, self.nu
        out = np.empty((x.shape[0], self.m.K))
        cache = self._r_cache
        for i in range(x.shape[0]):
            xi = x[i]
            key = (xi.tobytes(), float(rho[i]))
            r = cache.get(key)
            if r is None:
                r = cache[key] = self.rule.costs(xi[:nx] + xi[nx + nu :], xi[nx : nx + nu], float(rho[i]))
            out[i] = r
        return out

    def tail_bound(self, j: int, x: np.ndarray):
        """``(bound, v0, link)`` of the cost to go from period ``j`` at states ``x``: ``v0`` the
        cost of ``Λ0`` to the end, ``link`` a bound on the tails with a link (None without ``Λ0``)."""
        m, ep = self.m, self.ep
        lp = np.maximum(form_value(ep.lb[j], x), 0.0)
        if m.i0 is None:
            v0, link = None, None
            tb = lp + (ep.H - j) * m.c_min
        else:
            v0 = form_value(ep.v0[j], x)
            link = m.c_link + lp
            tb = np.minimum(v0, link)
        if ep.touching is not None:
            forms = ep.touching[:, j]  # (C, n + 1, n + 1)
            t = np.einsum("ci,bi->bc", forms[:, 0, 1:], x)
            vals = forms[:, 0, 0][None] + 2.0 * t + np.einsum("bi,cij,bj->bc", x, forms[:, 1:, 1:], x)
            tb = np.maximum(tb, vals.max(axis=1))
        return tb, v0, link

    def allowed(self, x, rho, cur, spent):
        """``(allowed (B, K), spent after (B, K))`` at the nodes' decisions."""
        B, K = x.shape[0], self.m.K
        if self.budget is None:
            return np.ones((B, K), dtype=bool), np.broadcast_to(spent[:, None], (B, K))
        r = self._r(x, rho)
        r_now = r[np.arange(B), cur][:, None]
        tol = ROUNDOFF * np.maximum(np.abs(r_now), 1.0)
        ok, after = budget_allows_batch(r_now, r + self.sign * tol, spent[:, None], self.cap)
        stay = np.arange(K)[None, :] == cur[:, None]
        ok = ok | stay
        after = np.where(stay, spent[:, None], after)
        return ok, after

    def worth_expanding(self, j: int, ok: np.ndarray, after: np.ndarray) -> np.ndarray:
        """The allowed requests of period ``j`` worth a child, ``(B, K)``, when some links are down.

        A request applies the certified topology within its links that are up and pays for all
        of its links. Free, a request with a link down costs more than requesting what it applies,
        for the same dynamics: only the requests whose links are all up are kept. Certified, such a
        request can be what the certificate allows (its ``r`` is compared, not the applied one's):
        among the allowed requests that apply the same topology, one that another beats on both the
        link cost and the budget spent after (ties: the lower index) is dropped, with proof (the
        same state, a larger or equal cost and a smaller or equal set of allowed tails).
        """
        m, ep = self.m, self.ep
        if self.budget is None:
            return ok & ep.through[j][None, :]
        amap, comm, K = ep.applied[j], m.comm, m.K
        same = (amap[:, None] == amap[None, :]) & ~np.eye(K, dtype=bool)  # [k, k']
        first = np.arange(K)[None, :] < np.arange(K)[:, None]  # k' < k
        spent = np.zeros_like(after) if math.isinf(self.cap) else after  # an infinite budget never runs out
        le = (comm[None, :] <= comm[:, None])[None] & (spent[:, None, :] <= spent[:, :, None])
        lt = (comm[None, :] < comm[:, None])[None] | (spent[:, None, :] < spent[:, :, None])
        beaten = (ok[:, None, :] & same[None] & le & (lt | first[None])).any(axis=2)
        return ok & ~beaten

    def run(self, best: float, best_path: list[int] | None, rel_gap: float, max_frontier: int):
        m, ep = self.m, self.ep
        H, K, n = ep.H, m.K, m.n
        x = self.xi0[None].copy()
        g = np.zeros(1)
        rho = np.array([self.rho0])
        cur = np.array([m.i_full])
        spent = np.zeros(1)
        parents: list[np.ndarray] = [np.array([-1])]
        acts: list[np.ndarray] = [np.array([-1])]
        bound_lb = math.inf  # least bound of a node dropped without proof (inf: the search is exact)
        nodes = 0
        best_at: tuple[str, int, int] | None = None
        shrink = 1.0 + rel_gap
        tb, v0, link = self.tail_bound(0, x)
        for j in range(H):
            keep, dropped = _split(g + tb, best, shrink)
            bound_lb = min(bound_lb, dropped)
            idx = np.flatnonzero(keep)
            if idx.size == 0:
                break
            x, g, rho, cur, spent = x[idx], g[idx], rho[idx], cur[idx], spent[idx]
            v0 = None if v0 is None else v0[idx]
            link = None if link is None else link[idx]
            ok, after = self.allowed(x, rho, cur, spent)
            if m.i0 is not None:
                closed = ok[:, m.i0] & (v0 <= link)
                if np.any(closed):
                    vals = np.where(closed, g + v0, np.inf)
                    i = int(np.argmin(vals))
                    if vals[i] < best:
                        best, best_at = float(vals[i]), ("close", j, int(idx[i]))
                    open_ = ~closed
                    x, g, rho, cur, spent = x[open_], g[open_], rho[open_], cur[open_], spent[open_]
                    ok, after, idx = ok[open_], after[open_], idx[open_]
            nodes += x.shape[0]
            if x.shape[0] == 0:
                break
            # children, in chunks; each is pruned by its own bound before it is kept
            keep_parts = []
            amap = ep.applied[j]  # None: every request applies itself
            for a in range(0, x.shape[0], max(1, _CHUNK_CHILDREN // K)):
                sl = slice(a, a + max(1, _CHUNK_CHILDREN // K))
                xs = x[sl]
                bsz = xs.shape[0]
                y = (xs @ m.phi_cat).reshape(bsz, K, n)
                q = np.einsum("bkj,bj->bk", (xs @ m.gram_cat).reshape(bsz, K, n), xs)
                if amap is None:
                    q = q + m.comm
                if ep.disturbed:
                    y += ep.d[j][None]
                    q += 2.0 * xs @ ep.lin[j].T + ep.const[j]
                ok_c = ok[sl]
                if amap is not None:  # request k moves as amap[k] does and pays its own links
                    y, q = y[:, amap], q[:, amap] + m.comm
                    ok_c = self.worth_expanding(j, ok_c, after[sl])
                gc = g[sl][:, None] + q
                bi, ki = np.nonzero(ok_c)
                cx, cg = y[bi, ki], gc[bi, ki]
                if j + 1 == H:
                    ctb, cv0, clink = np.zeros(bi.size), None, None
                else:
                    ctb, cv0, clink = self.tail_bound(j + 1, cx)
                ck, dropped = _split(cg + ctb, best, shrink)
                bound_lb = min(bound_lb, dropped)
                sel = np.flatnonzero(ck)
                bi_s, ki_s = bi[sel], ki[sel]
                ai_s = ki_s if amap is None else amap[ki_s]  # the topology applied
                keep_parts.append(
                    (
                        cx[sel],
                        cg[sel],
                        m.rho_a[ai_s] * rho[sl][bi_s] + m.rho_b[ai_s],
                        ai_s,
                        after[sl][bi_s, ki_s],
                        a + bi_s,  # position among this level's open rows
                        ki_s,  # the request
                        ctb[sel],
                        None if cv0 is None else cv0[sel],
                        None if clink is None else clink[sel],
                    )
                )
            cols = list(zip(*keep_parts))
            x, g, rho, cur, spent, par, req = (np.concatenate(c) for c in cols[:7])
            tb = np.concatenate(cols[7])
            v0 = None if cols[8][0] is None else np.concatenate(cols[8])
            link = None if cols[9][0] is None else np.concatenate(cols[9])
            # parents index this level's open rows; map them to the level's kept rows
            parents.append(idx[par])
            acts.append(req)
            if x.shape[0] > max_frontier:
                order = np.argsort(g + tb, kind="stable")
                cut = order[max_frontier:]
                bound_lb = min(bound_lb, float((g + tb)[cut].min()))
                order = np.sort(order[:max_frontier])
                x, g, rho, cur, spent, tb = (a_[order] for a_ in (x, g, rho, cur, spent, tb))
                v0 = None if v0 is None else v0[order]
                link = None if link is None else link[order]
                parents[-1], acts[-1] = parents[-1][order], acts[-1][order]
            if j + 1 == H and x.shape[0]:
                i = int(np.argmin(g))
                if g[i] < best:
                    best, best_at = float(g[i]), ("leaf", H, i)
        path = best_path
        if best_at is not None:
            kind, j, i = best_at
            acts_rev = []
            lvl = j
            while lvl > 0:
                acts_rev.append(int(acts[lvl][i]))
                i = int(parents[lvl][i])
                lvl -= 1
            path = acts_rev[::-1]
            if kind == "close":
                path += [m.i0] * (H - j)
        return best, path, min(bound_lb, best), bound_lb == math.inf, nodes


__all__ = ["Search"]

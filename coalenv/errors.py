"""coalenv's errors: one base class for everything that is the user's input, not a bug.

`CoalenvError` is the base of every error coalenv raises on purpose for bad
input, an unusable file, or a run that cannot go on. Each subclass also
derives from the builtin exception that Python's conventions expect there
(`ValueError` for a bad value, `TypeError` for an unknown keyword or a wrong
type, `KeyError` for a lookup, `FileExistsError` for a folder that is taken,
`ImportError` for a missing extra), so ``except ValueError`` keeps working.
The command-line tools print these as one line and exit with status 2; any
other exception is a bug and is shown with its traceback.
"""

from __future__ import annotations


class CoalenvError(Exception):
    """Base of every user-facing coalenv error (bad input, unusable file, run that cannot go on)."""


class ConfigError(CoalenvError, ValueError):
    """A configuration value is out of its valid range or of the wrong kind."""


class UnknownKeyError(ConfigError, TypeError):
    """An unknown configuration key or keyword argument.

    A `TypeError`, as Python raises for an unexpected keyword argument (the
    convention that clients such as TorchRL probe for), and a `ConfigError`.
    """


class ConfigTypeError(ConfigError, TypeError):
    """A configuration value of the wrong type (a bool where a number is expected, ...)."""


class ActionError(CoalenvError, ValueError):
    """An action an env cannot take: outside its action space, a dropped topology, a missing or unknown agent."""


class NeedsResetError(CoalenvError, RuntimeError):
    """``step()`` called before ``reset()`` or after the episode (or a sub-env's episode) ended."""


class UnknownNameError(CoalenvError, KeyError):
    """A topology or agent that does not exist, looked up by key (a `KeyError`, as a mapping raises).

    Printed without the quotes that `KeyError` adds, like the other errors.
    """

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class MissingFileError(CoalenvError, FileNotFoundError):
    """A file or folder the user named does not exist (a model, a run folder's ``args.yml``)."""


class MissingExtraError(CoalenvError, ImportError):
    """An optional dependency is not installed; the message says which extra to install."""


class UnknownScenarioError(ConfigError):
    """A scenario name that `coalenv.scenarios` does not know (the message lists the valid ones)."""


class DesignError(CoalenvError, RuntimeError):
    """The design cannot produce a usable table (e.g. Assumption 1 fails)."""


class VerificationError(CoalenvError, ValueError):
    """A gain set fails its numpy certificate check."""


class GainTableError(CoalenvError, ValueError):
    """A gain-table file is corrupt, truncated, or made for another config."""


class SweepError(CoalenvError, RuntimeError):
    """A sweep could not run (Ray missing, cluster unreachable, output folder taken)."""


class RunFolderError(CoalenvError, FileExistsError):
    """An output folder or file is taken by another run, or its path cannot hold what is written."""


class CheckpointError(CoalenvError, RuntimeError):
    """No checkpoint can be resumed from, or a resume would not be exact."""


class CacheWarning(UserWarning):
    """A design-cache entry or a cached gain table was unusable; it was discarded and rebuilt.

    The message names the file. The result is still correct (the entry is
    solved again), so this is a warning, not an error; see docs/choices.md
    ("The design cache heals itself").
    """


class NoCheckpointError(CheckpointError, FileNotFoundError):
    """A resume finds no checkpoint that loads (also a `FileNotFoundError`)."""


__all__ = [
    "CacheWarning",
    "ActionError",
    "CheckpointError",
    "CoalenvError",
    "ConfigError",
    "ConfigTypeError",
    "DesignError",
    "GainTableError",
    "NoCheckpointError",
    "MissingExtraError",
    "MissingFileError",
    "NeedsResetError",
    "RunFolderError",
    "SweepError",
    "UnknownKeyError",
    "UnknownNameError",
    "UnknownScenarioError",
    "VerificationError",
]

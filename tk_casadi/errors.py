"""Every exception and warning of tk_casadi (and of the plants in ``models``).

Each error subclasses the package root :class:`TkCasadiError` *and* the builtin it
refines, so ``except ValueError`` keeps working for callers who do not know the package,
while ``except TkCasadiError`` catches everything the library raises on purpose.
Warnings derive from :class:`TkCasadiWarning` (a :class:`RuntimeWarning`).

Errors::

    TkCasadiError
    ├── DataError                 (ValueError)        malformed data: shape, NaN/Inf, too few
    ├── OptionError               (ValueError)        an option or parameter has a bad value
    │   └── OptionTypeError       (TypeError)         ... or a value of the wrong type
    ├── NotPositiveDefiniteError  (numpy LinAlgError) a kernel matrix is not PD
    ├── PlantInputError           (ValueError)        bad state/action given to a plant
    ├── NonFiniteStateError       (FloatingPointError) a plant's state became NaN/Inf
    ├── PhysicsError              (RuntimeError)      the simulator failed; reset() first
    │   └── EpisodeEndError                           the environment ended the episode
    ├── SpaceError                (ValueError)        an environment's space does not fit
    ├── UnknownPlantError         (KeyError)          no plant registered under that name
    └── FileError                 (DataError)         a file cannot be used (``path`` names it)
        ├── ArtifactError                             a source artefact cannot be used
        │   ├── ArtifactMissingError                  ... a file of it is missing
        │   ├── ArtifactChecksumError                 ... a file was altered
        │   └── ArtifactFormatError                   ... a file is unreadable or ill-shaped
        ├── ExportError                               an export folder cannot be used
        │   ├── ExportMissingError                    ... a file it lists is missing
        │   ├── ExportChecksumError                   ... a file's SHA-256 differs
        │   ├── ExportFormatError                     ... unreadable, incomplete, ill-shaped
        │   └── ExportVersionError                    ... another format or CasADi version
        └── StudyFolderError                          a study folder holds another study

Warnings::

    TkCasadiWarning (RuntimeWarning)
    ├── JitterWarning             jitter was added to make a kernel matrix PD
    ├── FitWarning                a GP hyper-parameter fit did not report success
    ├── SearchWarning             a policy search did not report success
    ├── EpisodeWarning            an episode ended early: the plant failed mid-episode
    ├── InitialStateWarning       initial states drawn from an environment look non-Gaussian
    └── CompiledCodeWarning       compiled code is unavailable (pure MX used instead)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = [
    "ArtifactChecksumError",
    "ArtifactError",
    "ArtifactFormatError",
    "ArtifactMissingError",
    "CompiledCodeWarning",
    "DataError",
    "EpisodeEndError",
    "EpisodeWarning",
    "ExportChecksumError",
    "ExportError",
    "ExportFormatError",
    "ExportMissingError",
    "ExportVersionError",
    "FileError",
    "FitWarning",
    "InitialStateWarning",
    "JitterWarning",
    "NonFiniteStateError",
    "NotPositiveDefiniteError",
    "OptionError",
    "OptionTypeError",
    "PhysicsError",
    "PlantInputError",
    "SearchWarning",
    "SpaceError",
    "StudyFolderError",
    "TkCasadiError",
    "TkCasadiWarning",
    "UnknownPlantError",
]


class TkCasadiError(Exception):
    """Root of every error tk_casadi raises on purpose."""


class DataError(TkCasadiError, ValueError):
    """Training or query data is malformed: wrong shape, NaN/Inf entries, too few points."""


class OptionError(TkCasadiError, ValueError):
    """An option or physical parameter has an invalid value (the message names the field)."""


class OptionTypeError(OptionError, TypeError):
    """An option or physical parameter has a value of the wrong type."""


class NotPositiveDefiniteError(TkCasadiError, np.linalg.LinAlgError):
    """A kernel matrix stayed non-positive-definite after the allowed jitter."""


class PlantInputError(TkCasadiError, ValueError):
    """A state or action given to a plant is malformed (wrong shape, NaN, infinite)."""


class NonFiniteStateError(TkCasadiError, FloatingPointError):
    """A plant's state became NaN or infinite after a step."""


class PhysicsError(TkCasadiError, RuntimeError):
    """The physics simulator failed (e.g. MuJoCo diverged).

    The plant refuses to step again until :meth:`reset` is called, so a loop that catches
    this error cannot record the state the simulator falls back to as real data.
    """


class EpisodeEndError(PhysicsError):
    """The environment ended the episode (Gymnasium's ``terminated`` or ``truncated``)
    before the learner's last step; the learning loop handles it as a plant failure."""


class SpaceError(TkCasadiError, ValueError):
    """An environment's action or observation space, or an observation it returned, does
    not fit the plant protocol (a ``Discrete`` or image space, an observation of the wrong
    shape); the message names the space."""


class UnknownPlantError(TkCasadiError, KeyError):
    """No plant is registered under that name."""

    def __str__(self) -> str:  # the message as written: KeyError's str() quotes it
        return str(self.args[0]) if len(self.args) == 1 else super().__str__()


class FileError(DataError):
    """A file cannot be used.

    Attributes
    ----------
    path : pathlib.Path, the offending file
    message : str, what is wrong with it
    """

    def __init__(self, path, message: str) -> None:
        self.path = Path(path)
        self.message = message
        super().__init__(f"{self.path}: {message}")

    def __reduce__(self):  # picklable: errors cross process boundaries (CLI, studies)
        return type(self), (self.path, self.message)


class ArtifactError(FileError):
    """A source artefact (see :mod:`tk_casadi.transfer.artifact`) cannot be used."""


class ArtifactMissingError(ArtifactError):
    """A file of the artefact does not exist."""


class ArtifactChecksumError(ArtifactError):
    """A file's SHA-256 differs from the one the manifest records (altered or replaced)."""


class ArtifactFormatError(ArtifactError):
    """A file is unreadable, of another format or version, or holds ill-shaped arrays."""


class ExportError(FileError):
    """An export folder (see :mod:`tk_casadi.export`) cannot be used."""


class ExportMissingError(ExportError):
    """A file the export's manifest lists (or the manifest itself) does not exist."""


class ExportChecksumError(ExportError):
    """A file's SHA-256 differs from the manifest's record: altered, replaced or damaged."""


class ExportFormatError(ExportError):
    """A file is unreadable or incomplete, or a Function's signature differs from the
    manifest's."""


class ExportVersionError(ExportError):
    """The export is of another format version, or was written by another CasADi version
    than the running one (serialised Functions are tied to CasADi's version)."""


class StudyFolderError(FileError):
    """A study folder was made by another study configuration (see
    :mod:`tk_casadi.study`); ``path`` is its ``study.json``."""


class TkCasadiWarning(RuntimeWarning):
    """Root of every warning tk_casadi issues."""


class JitterWarning(TkCasadiWarning):
    """Jitter was added to a kernel matrix to make its Cholesky factorisation succeed."""


class FitWarning(TkCasadiWarning):
    """IPOPT did not report success while fitting GP hyper-parameters."""


class SearchWarning(TkCasadiWarning):
    """IPOPT ended a policy search without reporting success; the best iterate was kept."""


class EpisodeWarning(TkCasadiWarning):
    """An episode ended before its last step because the plant failed (see
    :func:`tk_casadi.learner.run_episode`)."""


class InitialStateWarning(TkCasadiWarning):
    """Initial states estimated from an environment's ``reset`` draws are far from
    Gaussian (e.g. uniform), which the learner's initial distribution assumes."""


class CompiledCodeWarning(TkCasadiWarning):
    """The compiled pair-sum routine could not be built or loaded; pure MX is used."""

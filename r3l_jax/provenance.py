"""Which code made a result: the git commit of the checkout, whether its tracked files had changes,
and the versions of the libraries that compute it. `experiments.train` records it in every run's
`config.json` and `summary.json`.

Outside a git checkout (the package installed from a wheel, or git missing) the commit and the
dirty flag are None: a run never fails for want of its provenance.
"""

from __future__ import annotations

import importlib.metadata
import platform
import subprocess
from pathlib import Path

# The distributions whose versions can change a number: the compiler and its runtime, the physics
# (MJX must match the C engine), the networks and optimizers, and the checkpoint format.
PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "optax", "orbax-checkpoint", "numpy")
# The directory holding this package: the checkout's root when the code runs from one.
SOURCE_ROOT = Path(__file__).resolve().parents[1]
GIT_TIMEOUT_S = 10


def package_versions(names: tuple[str, ...] = PACKAGES) -> dict[str, str | None]:
    """{distribution: installed version, or None where it is not installed}."""
    versions = {}
    for name in names:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def _git(source: Path, *args: str) -> str | None:
    """The stripped output of `git -C source args`, or None where git fails or is missing."""
    try:
        done = subprocess.run(
            ["git", "-C", str(source), *args], capture_output=True, text=True, timeout=GIT_TIMEOUT_S, check=True
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip()


def git_state(source: Path = SOURCE_ROOT) -> tuple[str | None, bool | None]:
    """(commit, dirty) of the checkout whose root is `source`, or (None, None) where `source` is no
    checkout's root: a wheel installed into a virtual environment that lies inside some other
    repository must not record that repository's commit. Dirty counts tracked files only, as
    `git describe --dirty` does: run directories and caches lie untracked in a working tree."""
    top = _git(source, "rev-parse", "--show-toplevel")
    if top is None or Path(top).resolve() != source.resolve():
        return None, None
    commit = _git(source, "rev-parse", "HEAD")
    changes = _git(source, "status", "--porcelain", "--untracked-files=no")
    return commit, None if commit is None or changes is None else bool(changes)


def provenance(source: Path = SOURCE_ROOT) -> dict:
    """{"commit", "dirty", "python", "versions"} of the code running now (see `git_state`)."""
    commit, dirty = git_state(source)
    return {"commit": commit, "dirty": dirty, "python": platform.python_version(), "versions": package_versions()}

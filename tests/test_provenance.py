"""`r3l_jax.provenance`: the commit and dirty flag of a checkout, None outside one, and the versions."""

import importlib.metadata
import shutil
import subprocess
from pathlib import Path

import jax
import pytest

from r3l_jax import provenance

needs_git = pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")


def git(repo: Path, *args: str) -> str:
    command = ["git", "-C", str(repo), "-c", "user.name=test", "-c", "user.email=test@example.com", *args]
    return subprocess.run(command, capture_output=True, text=True, check=True).stdout.strip()


@pytest.fixture
def checkout(tmp_path) -> Path:
    repo = tmp_path / "repo"
    repo.mkdir()
    git(repo, "init", "-q")
    (repo / "code.py").write_text("x = 1\n")
    git(repo, "add", "code.py")
    git(repo, "commit", "-q", "-m", "first")
    return repo


@needs_git
def test_a_checkout_gives_its_commit_and_whether_tracked_files_changed(checkout):
    head = git(checkout, "rev-parse", "HEAD")
    assert provenance.git_state(checkout) == (head, False)
    (checkout / "run_output.txt").write_text("untracked")  # run directories lie untracked in a tree
    assert provenance.git_state(checkout) == (head, False)
    (checkout / "code.py").write_text("x = 2\n")
    assert provenance.git_state(checkout) == (head, True)


@needs_git
def test_outside_a_checkout_or_below_another_ones_root_the_commit_is_none(checkout, tmp_path):
    outside = tmp_path / "site-packages"
    outside.mkdir()
    assert provenance.git_state(outside) == (None, None)
    # A wheel installed into a virtual environment inside some repository is not that repository's code.
    inside = checkout / ".venv" / "site-packages"
    inside.mkdir(parents=True)
    assert provenance.git_state(inside) == (None, None)


def test_without_git_the_commit_is_none(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))
    assert provenance.git_state(provenance.SOURCE_ROOT) == (None, None)


def test_the_record_names_the_installed_versions_and_none_for_a_missing_package():
    record = provenance.provenance()
    assert set(record) == {"commit", "dirty", "python", "versions"}
    assert record["versions"]["jax"] == jax.__version__
    for name in ("jaxlib", "mujoco", "flax", "optax"):
        assert record["versions"][name] == importlib.metadata.version(name)
    assert provenance.package_versions(("no-such-distribution-r3l",)) == {"no-such-distribution-r3l": None}

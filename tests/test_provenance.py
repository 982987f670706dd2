"""The commit a result records is the library checkout's, whatever the working directory."""

import importlib.metadata
import shutil
import subprocess

import pytest

from tcrl_jax import provenance


def git(directory, *args: str) -> str:
    return subprocess.run(["git", "-C", str(directory), "-c", "user.name=test", "-c",
                           "user.email=test@example.com", *args], capture_output=True,
                          text=True, check=True).stdout.strip()


def repository_with_a_commit(directory):
    directory.mkdir(parents=True)
    git(directory, "init", "-q")
    (directory / "README").write_text("another project\n")
    git(directory, "add", "README")
    git(directory, "commit", "-q", "-m", "another project's commit")
    return git(directory, "rev-parse", "--short", "HEAD")


def test_the_commit_is_the_library_checkouts_not_the_working_directorys(tmp_path,
                                                                           monkeypatch):
    library = subprocess.run(["git", "-C", str(provenance.PACKAGE_DIR), "rev-parse", "--short",
                              "HEAD"], capture_output=True, text=True)
    if library.returncode:
        pytest.skip("this copy of the library is not a git checkout")
    other = repository_with_a_commit(tmp_path / "project")
    monkeypatch.chdir(tmp_path / "project")
    monkeypatch.delenv("TCRL_COMMIT", raising=False)
    recorded = provenance.provenance()["commit"]
    assert recorded.removesuffix("+dirty") == library.stdout.strip() != other
    monkeypatch.setenv("TCRL_COMMIT", "abc1234")
    assert provenance.provenance()["commit"] == "abc1234"


def test_a_copy_that_no_repository_tracks_records_unknown(tmp_path):
    assert provenance.source_commit(tmp_path) == "unknown"  # no repository at all
    # An installed copy in a virtual environment inside another project's repository.
    repository_with_a_commit(tmp_path / "project")
    installed = tmp_path / "project" / ".venv" / "site-packages" / "tcrl_jax"
    installed.mkdir(parents=True)
    shutil.copy(provenance.__file__, installed)
    assert provenance.source_commit(installed) == "unknown"
    # Tracked there, it is that repository's commit, and "+dirty" once it is changed.
    git(tmp_path / "project", "add", "-f", str(installed / "provenance.py"))
    git(tmp_path / "project", "commit", "-q", "-m", "vendored")
    commit = git(tmp_path / "project", "rev-parse", "--short", "HEAD")
    assert provenance.source_commit(installed) == commit
    (installed / "provenance.py").write_text("# changed\n")
    assert provenance.source_commit(installed) == commit + "+dirty"


def test_the_version_is_the_source_trees_else_the_installed_ones(tmp_path, monkeypatch):
    tree = tmp_path / "tree"
    (tree / "tcrl_jax").mkdir(parents=True)
    (tree / "pyproject.toml").write_text('[project]\nname = "tcrl-jax"\nversion = "9.8.7"\n')
    assert provenance.library_version(tree / "tcrl_jax") == "9.8.7"
    # Another project's pyproject beside a copy, or none: the installed metadata's, if any.
    (tree / "pyproject.toml").write_text('[project]\nname = "other"\nversion = "1.0"\n')
    monkeypatch.setattr(provenance.importlib.metadata, "version", lambda name: "0.5.0")
    assert provenance.library_version(tree / "tcrl_jax") == "0.5.0"
    (tree / "pyproject.toml").unlink()

    def not_installed(name):
        raise provenance.importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(provenance.importlib.metadata, "version", not_installed)
    assert provenance.library_version(tree / "tcrl_jax") is None
    monkeypatch.undo()
    # This checkout, installed as the README says (editable): the tree's and the
    # metadata's versions agree.
    assert provenance.library_version() == importlib.metadata.version("tcrl-jax")


def test_the_xla_flags_a_result_ran_with_are_recorded(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_deterministic_ops=true")
    assert provenance.provenance()["xla_flags"] == "--xla_gpu_deterministic_ops=true"
    monkeypatch.delenv("XLA_FLAGS")
    assert provenance.provenance()["xla_flags"] == ""

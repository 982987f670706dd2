"""experiments/device_trim.py: what a device call does not read leaves the tree, and comes
back whole."""

import pathlib
import subprocess
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "experiments"))

import device_trim  # noqa: E402


def test_trim_keeps_the_named_runs_and_restores_the_rest(tmp_path, monkeypatch):
    files = {"experiments/carry/kept.tgz": 100, "experiments/carry/other.tgz": 1000,
             "experiments/carry/big.tgz.part00": 2000, "experiments/results/kept/a.csv": 10,
             "experiments/results/other/b.csv": 300, "experiments/results/logs/c.txt": 20,
             "experiments/results/study_x.md": 5, ".gitignore": 0}
    for name, size in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"x" * size)
    (tmp_path / ".gitignore").write_text("experiments/runs/\n")
    wheels = tmp_path / "experiments" / "runs" / "whl_min"
    wheels.mkdir(parents=True)
    (wheels / "w.whl").write_bytes(b"w" * 7)
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run(["git", "init", "-q"], cwd=tmp_path, check=True)
    subprocess.run(git + ["add", "-A"], cwd=tmp_path, check=True)
    subprocess.run(git + ["commit", "-qm", "tree"], cwd=tmp_path, check=True)
    monkeypatch.setattr(device_trim, "ROOT", tmp_path)
    monkeypatch.setattr(device_trim, "CARRY", tmp_path / "experiments" / "carry")
    monkeypatch.setattr(device_trim, "RESULTS", tmp_path / "experiments" / "results")
    monkeypatch.setattr(device_trim, "ASIDE", tmp_path / "experiments" / "runs" / "trimmed")
    monkeypatch.setattr(device_trim, "WHEELS", wheels)
    whole = device_trim.carried_bytes()
    assert whole == sum(files.values()) + len("experiments/runs/\n") + 7

    moved = device_trim.trim({"kept"})
    assert sorted(p.name for p in moved) == ["big.tgz.part00", "logs", "other", "other.tgz"]
    # The kept run's archive and results, the study tables, the wheels.
    assert device_trim.carried_bytes() == 100 + 10 + 5 + len("experiments/runs/\n") + 7
    with pytest.raises(SystemExit, match="earlier trim"):
        device_trim.trim({"kept"})

    assert device_trim.restore() == 4
    assert device_trim.carried_bytes() == whole
    assert not device_trim.ASIDE.exists()
    deleted = subprocess.run(["git", "ls-files", "--deleted"], cwd=tmp_path, check=True,
                             capture_output=True, text=True).stdout
    assert deleted == ""

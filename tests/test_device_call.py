"""experiments/device_call.sh: what a device call leaves in $OUT comes back whole."""

import os
import pathlib
import subprocess
import sys
import tarfile

ROOT = pathlib.Path(__file__).resolve().parents[1]

WRITER = """import pathlib, sys
out = pathlib.Path(sys.argv[1])
for index in range(int(sys.argv[2])):
    (out / f"reading_{index}.json").write_text(str(index))
for index in range(int(sys.argv[3])):
    (out / f"run_{index}.tgz").write_bytes(bytes([index]))
(out / "deep" / "er").mkdir(parents=True)
(out / "deep" / "er" / "note.txt").write_text("deep")
print("# wrote them")
"""


def call(tmp_path: pathlib.Path, readings: int, archives: int) -> tuple[str, pathlib.Path]:
    out = tmp_path / "out"
    out.mkdir(parents=True)
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    env = {**os.environ, "OUT": str(out), "TCRL_COMMIT": "test", "PYTHON": sys.executable,
           "WHEELS": str(tmp_path / "no_wheels"), "PATH": "/usr/bin:/bin"}  # no nvidia-smi
    result = subprocess.run(["bash", "experiments/device_call.sh", "--python", str(script),
                             str(out), str(readings), str(archives)], cwd=ROOT, env=env,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    return result.stdout, out


def files_under(folder: pathlib.Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def test_more_files_than_the_tool_returns_travel_in_one_tar_beside_the_runs_archives(
        tmp_path):
    stdout, out = call(tmp_path, readings=6, archives=2)
    # 6 readings, 2 archives, the deep note and the script's log: 10 files.
    assert "held 10 files, more than the 8 the device tool returns: 8 of them" in stdout
    assert files_under(out) == ["bundle.tar", "run_0.tgz", "run_1.tgz"]
    with tarfile.open(out / "bundle.tar") as bundle:
        names = sorted(name.removeprefix("./") for name in bundle.getnames()
                       if bundle.getmember(name).isfile())
        assert names == ["deep/er/note.txt", *[f"reading_{i}.json" for i in range(6)],
                         "writer.txt"]
        assert bundle.extractfile("./reading_5.json").read() == b"5"
        assert b"# wrote them" in bundle.extractfile("./writer.txt").read()


def test_a_call_within_the_limit_is_left_as_it_is_and_too_many_archives_are_named(
        tmp_path):
    stdout, out = call(tmp_path, readings=2, archives=1)
    assert "bundle.tar" not in stdout
    assert files_under(out) == ["deep/er/note.txt", "reading_0.json", "reading_1.json",
                                "run_0.tgz", "writer.txt"]
    stdout, out = call(tmp_path / "second", readings=0, archives=8)
    assert "8 of them runs' archives: more than the 8 the device tool returns" in stdout

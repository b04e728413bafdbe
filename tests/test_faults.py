"""Faults of the environment end in one line and a documented exit code, before any work where they
can be seen in advance, and never lose or mislabel a finished result (`cli.guard.guarded`,
`core.storage`; damaged chunks, a write failing mid-run and the lock are test_store.py's)."""

import os
import signal
import subprocess
import sys
import time

import pytest

from hipexo_jax.cli import main as cli
from hipexo_jax.core import errors

from short import CHUNK, SHORT_TOML  # noqa: E402


def one_line(capsys):
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1, err
  return err[0]


@pytest.mark.parametrize("argv", [["run"], ["compare"], ["paper"], ["landscape", "--preset", "adults"]])
def test_out_under_a_file_is_refused_before_any_work(tmp_path, capsys, argv):
  blocker = tmp_path / "file"
  blocker.write_text("x")
  assert cli.main(argv + ["--out", str(blocker / "sub")]) == errors.EXIT_OUTPUT
  assert "is a file, not a folder" in one_line(capsys)
  assert blocker.read_text() == "x"


@pytest.mark.parametrize("argv", [["landscape"], ["bench", "--population", "2"]])
def test_json_file_under_a_file_is_refused(tmp_path, capsys, argv):
  (tmp_path / "file").write_text("x")
  assert cli.main(argv + ["--out", str(tmp_path / "file" / "result.json")]) == errors.EXIT_OUTPUT
  assert "not a folder" in one_line(capsys)


def test_too_little_free_space_is_refused_before_any_work(tmp_path, capsys, monkeypatch):
  monkeypatch.setenv("HIPEXO_MIN_FREE_MB", str(10 ** 12))
  assert cli.main(["run", "--out", str(tmp_path / "o")]) == errors.EXIT_OUTPUT
  assert "MB free" in one_line(capsys) and not (tmp_path / "o").exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_unwritable_out_is_refused(tmp_path, capsys):
  ro = tmp_path / "ro"
  ro.mkdir(mode=0o500)
  assert cli.main(["run", "--out", str(ro / "o")]) == errors.EXIT_OUTPUT
  assert "no permission" in one_line(capsys)


@pytest.mark.parametrize("seed", ["-1", "4294967296", "99999999999999999999"])
def test_seed_outside_the_prng_range(tmp_path, capsys, seed):
  assert cli.main(["run", "--seed", seed, "--out", str(tmp_path / "o")]) == errors.EXIT_BAD_INPUT
  assert "seed" in one_line(capsys) and not (tmp_path / "o").exists()


def _small_filesystem(path, size: str) -> bool:
  path.mkdir()
  if os.geteuid() != 0:
    return False
  return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                        capture_output=True).returncode == 0


@pytest.mark.slow
def test_a_really_full_filesystem(tmp_path):
  """`hipexo run` into a 64 KiB tmpfs (the chunks fit, the plots do not): exit 4, one line
  naming the path and 'No space left', no temporary file, the finished chunks kept; the folder
  copied to a disk with space resumes from them (no chunk recomputed). Needs root to mount."""
  small = tmp_path / "small"
  if not _small_filesystem(small, "64k"):
    pytest.skip("mounting a tmpfs needs root")
  try:
    cfg = tmp_path / "c.toml"
    cfg.write_text(f"[study]\nsubjects = {CHUNK + 1}\nchunk_size = {CHUNK}\nseed = 8\n" + SHORT_TOML)
    out = small / "run"
    r = subprocess.run(
      [sys.executable, "-m", "hipexo_jax.cli", "run", "--config", str(cfg), "--out", str(out), "--quiet"],
      capture_output=True,
      text=True,
      timeout=900,
      env=dict(os.environ, HIPEXO_MIN_FREE_MB="0"),
    )
    err = r.stderr.strip().splitlines()
    assert r.returncode == errors.EXIT_OUTPUT and len(err) == 1 and "No space left" in err[0], r.stderr
    left = sorted(p.name for p in out.rglob("*") if p.is_file())
    assert not [n for n in left if ".tmp" in n], left
    chunks = sorted((out / "chunks").glob("chunk_*.npz"))
    assert chunks, left
    import shutil
    roomy = tmp_path / "roomy"
    shutil.copytree(out, roomy)
    stamps = {p.name: p.stat().st_mtime_ns for p in (roomy / "chunks").glob("chunk_*.npz")}
    r = subprocess.run(
      [sys.executable, "-m", "hipexo_jax.cli", "run", "--config", str(cfg), "--out", str(roomy), "--quiet"],
      capture_output=True,
      text=True,
      timeout=900,
    )
    assert r.returncode == 0, r.stderr
    assert {n: (roomy / "chunks" / n).stat().st_mtime_ns for n in stamps} == stamps and (roomy / "study.nc").exists()
  finally:
    subprocess.run(["umount", str(small)], capture_output=True)


@pytest.mark.slow
@pytest.mark.p1
def test_ctrl_c_exits_130_in_one_line_and_keeps_finished_chunks(tmp_path):
  """SIGINT while the second chunk runs (no subject stops early: 20 s of assisted walking each, a
  few segments): exit 130 within a segment, one line, the first chunk kept, nothing temporary."""
  cfg = tmp_path / "c.toml"
  toml = SHORT_TOML.replace("stop_count = 3", "stop_count = 1000").replace("max_assist_s = 12.0", "max_assist_s = 20.0")
  cfg.write_text(f"[study]\nsubjects = {2 * CHUNK}\nchunk_size = {CHUNK}\nseed = 4\n" + toml)
  out = tmp_path / "o"
  proc = subprocess.Popen([sys.executable, "-m", "hipexo_jax.cli", "run", "--config", str(cfg), "--out", str(out),
                           "--json"], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
  deadline = time.time() + 600
  while time.time() < deadline and not list((out / "chunks").glob("chunk_*.npz")):
    time.sleep(0.2)
  proc.send_signal(signal.SIGINT)
  t_signal = time.time()
  _, err = proc.communicate(timeout=600)
  assert proc.returncode == errors.EXIT_INTERRUPTED, err
  assert time.time() - t_signal < 30  # a segment is ~4 s of wall time
  assert not (out / "chunks" / "chunk_00001.npz").exists() and not (out / "study.nc").exists()
  lines = [ln for ln in err.strip().splitlines() if ln.strip()]
  assert len(lines) == 1 and "interrupted" in lines[0], err
  assert (out / "chunks" / "chunk_00000.npz").exists()
  assert not [p for p in (out / "chunks").iterdir() if ".tmp" in p.name]


@pytest.mark.parametrize(
  "text,field",
  [
    (b"[protocol]\npeak_bounds_pct = [15.0]\n", "list of 2"),
    (b"[protocol]\npeak_bounds_pct = ['a', 'b']\n", "element 0 ('a') must be a number"),
    (
      b"[protocol.personalizer]\nmethod = 'lspi'\nexplore_std_pct = [1.0, 'x']\n",
      "protocol.personalizer.explore_std_pct",
    ),
    (b"subjects = 3\n", "subjects = 3 is not allowed at the top level"),
    (b"\xff\xfe\x00garbage", "not UTF-8"),
    (b"[study\n", "not valid TOML"),
  ],
)
def test_config_errors_name_the_file_and_the_field(tmp_path, capsys, text, field):
  cfg = tmp_path / "bad.toml"
  cfg.write_bytes(text)
  assert cli.main(["run", "--config", str(cfg), "--out", str(tmp_path / "o")]) == errors.EXIT_BAD_INPUT
  line = one_line(capsys)
  assert str(cfg) in line and field in line, line
  assert not (tmp_path / "o").exists()


def test_empty_config_means_all_defaults(tmp_path, capsys):
  from hipexo_jax.study import config
  cfg = tmp_path / "empty.toml"
  cfg.write_text("")
  assert config.study_spec(str(cfg)) == config.study_spec(None)
  assert "all defaults" in one_line(capsys)


@pytest.mark.parametrize("argv", [["simulate", "--subjects", "10000000"],
                                  ["landscape", "--preset", "adults", "--subjects", "100000", "--chunk-size", "100000"],
                                  ["run", "--subjects", "10000000", "--chunk-size", "10000000"]])
def test_oversized_batches_are_refused_with_the_estimate(tmp_path, capsys, argv):
  """A batch beyond the free memory is refused before it is built, with the estimate and the limit."""
  argv = argv + (["--out", str(tmp_path / "o")] if argv[0] != "simulate" else [])
  assert cli.main(argv) == errors.EXIT_BAD_INPUT
  line = one_line(capsys)
  assert "GiB" in line and "free" in line, line
  assert not (tmp_path / "o" / "chunks").exists() or not list((tmp_path / "o" / "chunks").iterdir())

"""The README's commands as written: its Python example runs and does what it says; its shell
commands are the ones CI runs (the test command) or run here verbatim after their install part,
which this environment has already done (the main job and the notebook, under `slow`)."""

import os
import pathlib
import re
import shutil
import subprocess
import sys

import pytest

pytestmark = pytest.mark.p1

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
SHELL = re.findall(r"```bash\n(.*?)```", README, re.S)
INSTALL = re.compile(
  r"^python3 -m venv \.venv && \. \.venv/bin/activate && pip install -e (?:\.|\"\.\[\w+\]\") && "
  r"|^pip install -e \"\.\[\w+\]\" && "
)


def _commands():
  """{name: the command after its install part}, for the README's three shell lines."""
  assert len(SHELL) == 3, SHELL
  got = {}
  for block in SHELL:
    (line,) = block.strip().splitlines()
    rest = INSTALL.sub("", line)
    assert rest != line, f"an install part this test does not know: {line!r}"
    got["tests" if "pytest" in rest else "notebook" if "jupyter" in rest else "main"] = rest
  assert set(got) == {"main", "tests", "notebook"}, got
  return got


def test_readme_python_example_runs(tmp_path, capsys):
  blocks = re.findall(r"```python\n(.*?)```", README, re.S)
  assert len(blocks) == 1
  cwd = os.getcwd()
  os.chdir(tmp_path)
  try:
    exec(compile(blocks[0], "README.md", "exec"), {})
  finally:
    os.chdir(cwd)
  out = capsys.readouterr().out.strip().splitlines()
  assert out and out[0].startswith("0.0 "), out  # as the README says: no one converges in the toy
  for f in ("study.nc", "convergence.png", "population.png"):
    assert (tmp_path / "out" / "example" / f).is_file(), f


def test_the_test_command_is_what_ci_runs():
  """`.ci/run` runs the README's test line as written (install and all), then the slow tests."""
  ci = (ROOT / ".ci" / "run").read_text()
  (line,) = [b.strip() for b in SHELL if "pytest" in b]
  assert line in ci.splitlines(), (line, ci)
  assert "python -m pytest -q -m slow" in ci.splitlines()
  lint = [i for i, ln in enumerate(ci.splitlines()) if "ruff check" in ln]
  assert lint and lint[0] < ci.splitlines().index(line), "ruff check runs before the tests"


@pytest.mark.slow
def test_the_main_job_and_the_notebook_run_as_written(tmp_path):
  """From a copy of the project's root (its package linked, so the install stays this one):
  `hipexo run` as the README writes it, then the notebook command as the README writes it, which
  reads the main job's out/run/study.nc and writes out/run/convergence.ipynb."""
  cmds = _commands()
  root = tmp_path / "root"
  root.mkdir()
  for name in ("pyproject.toml", "hipexo_jax"):
    (root / name).symlink_to(ROOT / name)
  shutil.copytree(ROOT / "notebooks", root / "notebooks")  # a copy: the notebook's --output is relative to it
  env = {**os.environ, "PATH": f"{pathlib.Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
  r = subprocess.run(cmds["main"], shell=True, cwd=root, env=env, capture_output=True, text=True, timeout=3600)
  assert r.returncode == 0, r.stderr[-3000:]
  assert (root / "out" / "run" / "study.nc").is_file() and "wrote " in r.stdout
  r = subprocess.run(cmds["notebook"], shell=True, cwd=root, env=env, capture_output=True, text=True, timeout=900)
  assert r.returncode == 0, r.stderr[-3000:]
  assert (root / "out" / "run" / "convergence.ipynb").is_file()
  shutil.rmtree(root / "out")


def test_the_docs_keep_commit_hashes_and_dates_in_measurements_only():
  """History lives in docs/measurements.md and the results' metadata: the other docs (and the
  README) name no commit (a 7–12-character hex word with digits and letters) and no date
  (YYYY-MM-DD) outside a results path (a folder or file named for the commit or day that wrote
  it); at most 10 commits in such paths."""
  import re
  word = r"(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,12}"
  date = r"20\d\d-[01]\d-[0-3]\d"
  bare, dates, in_paths = [], [], 0
  for f in sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]:
    if f.name == "measurements.md":
      continue
    text = f.read_text()
    bare += [f"{f.name}: {m.group()}" for m in re.finditer(rf"(?<![\w/.-]){word}(?![\w/-])", text)]
    dates += [f"{f.name}: {m.group()}" for m in re.finditer(rf"(?<![\w/.-]){date}(?![\w/-]|[\w.-]*\.\w+`)", text)]
    in_paths += len(re.findall(rf"(?<=[_/]){word}(?=[_/.])", text))
  assert not bare, bare
  assert not dates, dates
  assert in_paths <= 10, in_paths


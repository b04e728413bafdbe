"""The README's Python example runs as written (in a temporary folder) and does what it says."""

import os
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_readme_python_example_runs(tmp_path, capsys):
  blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
  assert len(blocks) == 1
  cwd = os.getcwd()
  os.chdir(tmp_path)
  try:
    exec(compile(blocks[0], "README.md", "exec"), {})
  finally:
    os.chdir(cwd)
  out = capsys.readouterr().out.strip().splitlines()
  assert out, "the example prints its summary"
  assert (tmp_path / "out/example/study.nc").is_file()
  assert (tmp_path / "out/example/convergence.png").is_file()
  assert (tmp_path / "out/example/population.png").is_file()

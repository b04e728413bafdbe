"""The package's folders are its layers: every import runs downward (or within a folder, without
a circle), and no module defers an import of the package's own to dodge one."""

import ast
import pathlib

import hipexo_jax

PKG = pathlib.Path(hipexo_jax.__file__).parent
# Lower first; a folder may import only the folders before it on this list, and itself. Folders on
# one line are siblings: neither imports the other.
LAYERS = [("core",), ("physics", "personalize", "report"), ("people",), ("experiment",), ("study",), ("cli",)]
RANK = {f: i for i, line in enumerate(LAYERS) for f in line}
DEFERRED_OK = {"__init__.py", "cli/main.py"}  # the documented deferred imports (hipexo_jax/__init__.py)


def _imports():
  """{module: [(imported module, lineno, deferred)]} over the package's own modules."""
  mods = {".".join(p.relative_to(PKG.parent).with_suffix("").parts).removesuffix(".__init__"): p
          for p in PKG.rglob("*.py")}
  out = {}
  for name, path in mods.items():
    tree = ast.parse(path.read_text())
    top = set(map(id, tree.body))
    found = []
    for node in ast.walk(tree):
      if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("hipexo_jax"):
        targets = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in mods else node.module for a in node.names]
      elif isinstance(node, ast.Import):
        targets = [a.name for a in node.names if a.name.startswith("hipexo_jax")]
      else:
        continue
      for t in targets:
        found.append((t, node.lineno, id(node) not in top))
    out[name] = found
  return out, mods


def _folder(module: str) -> str | None:
  parts = module.split(".")
  return parts[1] if len(parts) > 2 else None  # hipexo_jax.<folder>.<module>


def test_imports_run_downward_only():
  imports, mods = _imports()
  up = [f"{m} imports {t} (line {ln})" for m, found in imports.items() for t, ln, _ in found
        if _folder(m) and _folder(t) and _folder(t) != _folder(m) and RANK[_folder(t)] >= RANK[_folder(m)]]
  assert not up, up
  folders = {_folder(m) for m in mods} - {None}
  assert folders == set(RANK), folders ^ set(RANK)  # every folder is a layer


def test_no_circle_between_modules():
  imports, _ = _imports()
  graph = {m: {t for t, _, _ in found if t in imports and t != m and t != "hipexo_jax"} for m, found in imports.items()}
  state = {}

  def visit(v, path):
    state[v] = "open"
    for w in graph[v]:
      if state.get(w) == "open":
        raise AssertionError(" -> ".join(path[path.index(w):] + [w]) if w in path else f"{v} -> {w}")
      if w not in state:
        visit(w, path + [w])
    state[v] = "done"
  for v in graph:
    if v not in state:
      visit(v, [v])


def test_no_deferred_import_of_the_package_but_the_documented_ones():
  imports, mods = _imports()
  deferred = [f"{m} line {ln}: {t}" for m, found in imports.items() for t, ln, d in found
              if d and str(mods[m].relative_to(PKG)) not in DEFERRED_OK]
  assert not deferred, deferred
  assert "deferred" in (PKG / "__init__.py").read_text() and "deferred import" in (PKG / "cli" / "main.py").read_text()


def test_the_checker_sees_an_upward_import(tmp_path, monkeypatch):
  """The rules above fail on a module that imports a higher layer (the check can fail)."""
  fake = tmp_path / "hipexo_jax"
  for f in ("core", "study"):
    (fake / f).mkdir(parents=True)
    (fake / f / "__init__.py").write_text("")
  (fake / "__init__.py").write_text("")
  (fake / "core" / "bad.py").write_text("from hipexo_jax.study import spec\n")
  (fake / "study" / "spec.py").write_text("x = 1\n")
  monkeypatch.setattr(__import__(__name__), "PKG", fake)
  imports, _ = _imports()
  assert ("hipexo_jax.study.spec", 1, False) in imports["hipexo_jax.core.bad"]
  try:
    test_imports_run_downward_only()
  except AssertionError as e:
    assert "core.bad imports hipexo_jax.study.spec" in str(e)
  else:
    raise AssertionError("an upward import passed")


TREE_LIMIT_BYTES = 48 * 10 ** 6  # 48 MB: the checkout a device call carries (its limit 64 MiB), with room


def test_the_tracked_tree_travels():
  """Every file git tracks, together, under 48 MB: a device call sends the working tree (limit
  64 MiB), and every clone carries it; studies keep their sealed study.nc, not their chunk files
  (results/README.md)."""
  import subprocess
  root = PKG.parent
  files = subprocess.run(["git", "ls-files", "-z"], cwd=root, capture_output=True, check=True).stdout.split(b"\0")
  total = sum((root / f.decode()).stat().st_size for f in files if f and (root / f.decode()).is_file())
  assert total < TREE_LIMIT_BYTES, f"{total / 1e6:.1f} MB tracked"


def test_functions_stay_short_and_the_protocol_state_in_parts():
  """No function or method in the package longer than 80 lines, and `ProtocolState` of at most 8
  direct fields (issue 49: a body one can read, a state in named parts)."""
  import ast
  long = []
  for path in sorted(PKG.rglob("*.py")):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
      if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno + 1 > 80:
        long.append(f"{path.relative_to(PKG.parent)}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1})")
      if isinstance(node, ast.ClassDef) and node.name == "ProtocolState":
        fields = [x for x in node.body if isinstance(x, ast.AnnAssign)]
        assert 0 < len(fields) <= 8, [ast.unparse(x.target) for x in fields]
  assert not long, long

"""Cold and warm start-up of `hipexo run` (issue 18.4): the main job, started twice on one fresh
persistent compilation cache ($HIPEXO_CACHE_DIR), each time stopped with Ctrl-C once its first
segment of simulation has run.

Per start it reports the seconds from the process's start to its first progress line (imports,
sampling and building the subjects, tracing and compiling the loop, then the first segment: 10 s
of simulated walking) and the start-up the progress line itself names (the loop's trace and
compile, or its load from the cache), with the exit code (130: stopped as asked).

  python sims/startup.py [--warm K] [--json F] [-- extra `hipexo run` arguments]
"""

import argparse
import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import tempfile
import time

RUN = "import sys; from hipexo_jax.cli import main; sys.exit(main())"
LINE = re.compile(r"start-up (\d+) s \(compile\); simulated")


def start_once(cache: str, out: str, extra: list, timeout_s: float) -> dict:
  """One `hipexo run` into `out` on the cache folder `cache`, stopped after its first segment."""
  env = dict(os.environ, HIPEXO_CACHE_DIR=cache, HIPEXO_PROGRESS="1", PYTHONUNBUFFERED="1")
  t0 = time.perf_counter()
  p = subprocess.Popen([sys.executable, "-c", RUN, "run", "--out", out, *extra], env=env,
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
  buf, first, named = b"", None, None
  os.set_blocking(p.stderr.fileno(), False)
  while p.poll() is None and time.perf_counter() - t0 < timeout_s:
    chunk = p.stderr.read() or b""
    buf += chunk
    m = LINE.search(buf.decode(errors="replace"))
    if m:
      first, named = time.perf_counter() - t0, int(m.group(1))
      break
    time.sleep(0.05)
  if p.poll() is None:
    p.send_signal(signal.SIGINT)
  try:
    rc = p.wait(timeout=120)
  except subprocess.TimeoutExpired:
    p.kill()
    rc = p.wait()
  if first is None:
    tail = (buf + (p.stderr.read() or b"")).decode(errors="replace").replace("\r", "\n").strip().splitlines()[-3:]
    raise RuntimeError(f"hipexo run showed no progress line in {timeout_s:.0f} s (exit {rc}): {' | '.join(tail)}")
  return {"first_progress_s": round(first, 2), "startup_named_s": named, "exit_code": rc}


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--warm", type=int, default=1, help="warm starts after the cold one (default 1)")
  ap.add_argument(
    "--timeout", type=float, default=600.0, help="seconds to wait for the first progress line (default 600)"
  )
  ap.add_argument("--json", help="also write the result to this JSON file")
  ap.add_argument("extra", nargs="*", help="arguments passed on to `hipexo run` (after --)")
  args = ap.parse_args(argv)
  import jax  # only to name the platform in the result (the runs are subprocesses)
  result = {"platform": jax.default_backend(), "device": str(jax.devices()[0].device_kind),
            "command": "hipexo run " + " ".join(args.extra), "starts": []}
  with tempfile.TemporaryDirectory() as tmp:
    cache = str(pathlib.Path(tmp) / "cache")
    for i, kind in enumerate(["cold"] + ["warm"] * args.warm):
      r = start_once(cache, str(pathlib.Path(tmp) / f"run{i}"), args.extra, args.timeout)
      result["starts"].append({"cache": kind, **r})
      print(f"{kind:5s} start: first progress after {r['first_progress_s']:.1f} s "
            f"(start-up it names: {r['startup_named_s']} s), exit {r['exit_code']}", flush=True)
  if args.json:
    pathlib.Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())

"""How well the progress bar's ETA holds: runs `hipexo run ARGS` with the bar on
(HIPEXO_PROGRESS=1) and its ETA logged (HIPEXO_ETA_LOG), then compares each ETA with the time that
actually remained (the run's end minus the moment of the estimate), from 10 % of the run on.

  python sims/eta_check.py --out out/eta_main -- --out out/eta_main_run
  python sims/eta_check.py --out out/eta_8 -- --subjects 8 --out out/eta_8_run

Writes OUT/eta.json (every estimate, its truth and relative error; the worst from 10 % on) and
prints the worst error, and OUT/trace.pkl: every call the bar got, with its clock
($HIPEXO_ETA_TRACE). `--replay OUT/trace.pkl` feeds a recorded run's calls to the current code's bar
(a fake clock) and reports the same, in a second and without running anything:

  python sims/eta_check.py --out out/eta_main_replay --replay out/eta_main/trace.pkl"""

import argparse
import json
import os
import pickle
import pathlib
import subprocess
import sys
import tempfile
import time


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--out", required=True, help="folder for eta.json")
  ap.add_argument("--replay", help="a trace.pkl of an earlier check: its calls replayed to the current bar")
  ap.add_argument("args", nargs=argparse.REMAINDER, help="-- then the arguments of `hipexo run`")
  a = ap.parse_args(argv)
  run_args = a.args[1:] if a.args[:1] == ["--"] else a.args
  out = pathlib.Path(a.out)
  out.mkdir(parents=True, exist_ok=True)
  if a.replay:
    trace = pickle.loads(pathlib.Path(a.replay).read_bytes())
    t0, t1, run_args = trace["t0"], trace["t1"], trace["command"][2:]
    estimates = replay(trace["events"])
  else:
    log, tr = pathlib.Path(tempfile.mkdtemp()) / "eta.log", out / "trace.pkl"
    env = {**os.environ, "HIPEXO_PROGRESS": "1", "HIPEXO_ETA_LOG": str(log), "HIPEXO_ETA_TRACE": str(tr) + ".part"}
    t0 = time.time()
    r = subprocess.run([sys.executable, "-m", "hipexo_jax.cli", "run", *run_args], env=env, stdout=subprocess.DEVNULL,
                       stderr=subprocess.PIPE, text=True)
    t1 = time.time()
    if r.returncode != 0:
      print(r.stderr[-2000:], file=sys.stderr)
      return r.returncode
    events = pickle.loads(pathlib.Path(str(tr) + ".part").read_bytes())
    tr.write_bytes(pickle.dumps({"t0": t0, "t1": t1, "command": ["hipexo", "run", *run_args], "events": events}))
    pathlib.Path(str(tr) + ".part").unlink()
    estimates = [tuple(float(x) for x in line.split()) for line in log.read_text().splitlines()]
  rows = []
  for at, eta in estimates:
    truth = t1 - at
    rows.append({"at_s": at - t0, "fraction": (at - t0) / (t1 - t0), "eta_s": eta, "remaining_s": truth,
                 "error": (eta - truth) / truth if truth > 0 else None})
  late = [x for x in rows if x["fraction"] >= 0.1 and x["error"] is not None]
  worst = max(late, key=lambda x: abs(x["error"])) if late else None
  result = {"command": ["hipexo", "run", *run_args], "wall_s": t1 - t0, "estimates": len(rows),
            "worst_from_10pct": worst, "rows": rows}
  (out / "eta.json").write_text(json.dumps(result, indent=1))
  print(f"run took {t1 - t0:.0f} s; {len(rows)} estimates; worst error from 10 % on: "
        + (f"{100 * worst['error']:+.0f} % at {100 * worst['fraction']:.0f} % of the run" if worst else "none"))
  return 0


def replay(events) -> list:
  """(wall clock, ETA) of each estimate the current code's bar makes when fed a trace's calls."""
  from hipexo_jax.core import progress
  from hipexo_jax.experiment import stream
  kind, init = events[0]
  clock = [0.0]
  sched = stream.schedule(compact=init.pop("threshold"))
  cls = progress.StudyBar if kind == "study" else progress.StreamBar
  bar = cls.__new__(cls)
  bar.clock = lambda: clock[0]
  os.environ.pop("HIPEXO_ETA_LOG", None)
  bar.__init__(**init, sched=sched)
  bar.bar.disable = True
  out = []
  for name, perf, wall, args in events[1:]:
    clock[0] = perf
    bar.last_eta_s = None
    getattr(bar, name)(*args)
    if name == "__call__" and bar.last_eta_s is not None:
      out.append((wall, bar.last_eta_s))
  return out


if __name__ == "__main__":
  sys.exit(main())

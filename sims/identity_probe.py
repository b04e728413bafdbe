"""Whether a change left the results as they were: every personalizer (LSPI, CMA-ES, BO with and
without the hyperparameter fit, the fixed timing, the oracle) on the corners of the accepted bodies
and speeds (30 kg / 1.2 m at the fastest speed, 200 kg / 2.2 m at the slowest, 200 kg / 1.2 m at
the fastest with an error-effort human), the nominal subject and 4 sampled adults, on a protocol cut
to 20 s + 90 s; the same LSPI run streamed through 3 lanes; two settings as lanes of one loop;
and fixed-mode walking (free, zero-torque, assisted) of the same bodies. Writes every output
array to OUT.npz. Against an earlier file it names the arrays that differ or are gone, and counts
the new ones (outputs added since, which the earlier code did not have). Run it on the code before the change and
after it, then compare the two files:

  git worktree add /tmp/old REV
  (cd /tmp/old && PYTHONPATH=/tmp/old python /path/to/sims/identity_probe.py /tmp/old.npz)
  python sims/identity_probe.py /tmp/new.npz --against /tmp/old.npz   # exit 1 if any array differs

It runs on the package's layout before the layers (issue 35) and after, so that the restructuring
itself can be checked.
"""

import argparse
import sys

import numpy as np

try:  # the layered package
  from hipexo_jax.experiment import evaluate, protocol, stream, trials
  from hipexo_jax.people import population
  from hipexo_jax.people.subjects import RANGES, Subject
  from hipexo_jax.personalize import bayesopt, lspi
  stream_fn = stream.stream
except ImportError:  # the flat package before it
  from hipexo_jax import bayesopt, evaluate, lspi, population, protocol, trials
  from hipexo_jax.subjects import RANGES, Subject
  stream_fn = trials.stream


def compare(old: dict, new: dict) -> tuple[list, list]:
  """(names of `old`'s arrays that `new` lacks or holds otherwise: shape, dtype or any bit, NaNs
  equal; names only `new` has)."""
  gone = sorted(set(old) - set(new))
  added = sorted(set(new) - set(old))
  same = lambda a, b: a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind in "fc")
  return gone + [k for k in old if k in new and not same(np.asarray(old[k]), np.asarray(new[k]))], added


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("out", help="the .npz to write")
  ap.add_argument("--against", help="an earlier run's .npz: compare every array (NaNs equal)")
  args = ap.parse_args(argv)
  m, h, v = RANGES["body_mass_kg"], RANGES["height_m"], RANGES["speed_mps"]
  subs = [
    Subject(body_mass_kg=m[0], height_m=h[0], speed_mps=v[1]),
    Subject(body_mass_kg=m[1], height_m=h[1], speed_mps=v[0]),
    Subject(body_mass_kg=m[1], height_m=h[0], speed_mps=v[1], adaptation="error_effort"),
    Subject(),
  ]
  subs += population.sample("adults", 4, seed=0)[0]
  cfg = protocol.ProtocolConfig(zero_torque_s=20.0, ramp_cycles=5, max_assist_s=90.0, capacity=64, metrics_cycles=10,
                                stop_count=3, personalizer=lspi.LSPIConfig(update_period=3))
  out = {}
  for name, c in (
    ("lspi", cfg),
    ("cmaes", cfg.replace(personalizer="cmaes")),
    ("bayesopt", cfg.replace(personalizer="bayesopt")),
    ("bayesopt_fit", cfg.replace(personalizer=bayesopt.BOConfig(fit_hypers=True))),
    ("fixed", cfg.replace(personalizer="fixed")),
    ("oracle", cfg.replace(personalizer="oracle")),
  ):
    out.update({f"{name}/{k}": np.asarray(x) for k, x in trials.run(subs, c, seed=3).items()})
  rows = {}
  stream_fn([(s, i, None) for i, s in enumerate(subs)], cfg, 3, seed=3,
            on_done=lambda idx, r: rows.update({int(j): {k: v[n] for k, v in r.items()} for n, j in enumerate(idx)}))
  out.update({f"streamed/{k}": np.stack([rows[i][k] for i in range(len(subs))]) for k in rows[0]})
  varied = cfg.replace(gamma=0.8, window_cycles=4)
  two = trials.run(subs[:4] * 2, cfg, seed=3, subject_ids=list(range(4)) * 2,
                   protocol_params=[cfg.traced()] * 4 + [varied.traced()] * 4)
  out.update({f"lanes/{k}": np.asarray(x) for k, x in two.items()})
  for mode in ("free", "zero-torque", "assist"):
    r = evaluate.simulate(subs, mode, timing_pct=(25.0, 40.0), n_cycles=6, warmup_cycles=3, seed=3)
    out.update({f"simulate_{mode}/{k}": np.asarray(x) for k, x in r.items()})
  np.savez_compressed(args.out, **out)
  print(f"{len(out)} arrays, {len(subs)} subjects -> {args.out}")
  if args.against:
    old = dict(np.load(args.against))
    differ, added = compare(old, out)
    print(
      f"against {args.against}: {len(differ)} of {len(old)} arrays differ or are gone"
      + (f": {', '.join(differ)}" if differ else "")
      + f"; {len(added)} new arrays"
      + (f" ({', '.join(added)})" if added else "")
    )
    return 1 if differ else 0
  return 0


if __name__ == "__main__":
  sys.exit(main())

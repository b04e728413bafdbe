"""Choose LSPI's unknown settings (γ, R_u, exploration, initial gains) on a physics-free surrogate.

The paper does not give γ, R_x, R_u, the exploration noise or the initial-policy distribution.
We choose defaults on a surrogate of the nominal subject: η over (t_peak, t_offset) is the
calibrated landscape (`hipexo_jax/assets/calibration.json`, bilinear interpolation) plus the
window noise measured in MJX (std 0.0025 for a 5-cycle window). The surrogate runs the library's
own `protocol.on_window` (the same action/sample/policy-update/stop logic as the full
simulation), thousands of trials in seconds. The physics run (`hipexo paper`) then checks the
choice. Prints success rate and median action updates per setting; R_x = 1 throughout (only
the ratio R_u / R_x matters).

Run:  python sims/tune_lspi.py
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax.experiment import protocol, surrogate
from hipexo_jax.core import runtime

WINDOW_S = surrogate.WINDOW_S


def make_trial(cfg: protocol.ProtocolConfig, n_windows: int):
  eta_of = surrogate.eta_function()

  def trial(p: protocol.ProtocolParams, key):
    s, _ = surrogate.windows(cfg, p, key, n_windows, eta_of)
    return s.learner.converged, s.learner.n_updates
  return trial


GRID = dict(samples=("all", "window"), lstd_iterations=(1, 3), gamma=(0.3, 0.5, 0.9),
            r_u=(3e-4, 1e-3, 1e-2), explore=(1.0, 2.0, 3.0), gain_range=(0.5, 1.0, 3.0))


def evaluate_grid(trials=400, seed=0, grid=GRID):
  n_windows = int(900 / WINDOW_S)
  rows = []
  for samples, iters in itertools.product(grid["samples"], grid["lstd_iterations"]):
    cfg = protocol.ProtocolConfig().replace(samples=samples, lstd_iterations=iters)
    trial = runtime.jit(jax.vmap(jax.vmap(make_trial(cfg, n_windows), in_axes=(None, 0)), in_axes=(0, None)))
    combos = [(samples, iters) + c for c in itertools.product(
        grid["gamma"], grid["r_u"], grid["explore"], grid["gain_range"])]
    ps = [cfg.replace(gamma=gm, r_u=((r, 0.0), (0.0, r)), explore_std_pct=(e, e), init_gain_low=(-g, -g),
                      init_gain_high=(g, g)).traced() for _, _, gm, r, e, g in combos]
    pp = jax.tree.map(lambda *x: jnp.asarray(np.stack(x)), *ps)
    keys = jax.random.split(jax.random.key(seed), trials)
    conv, n = (np.asarray(v) for v in trial(pp, keys))
    for c, cv, nn in zip(combos, conv, n):
      rows.append((c, float(cv.mean()), float(np.median(nn[cv])) if cv.any() else float("nan")))
  return rows


def main():
  rows = evaluate_grid()
  print("samples iters gamma   R_u  explore  gain_range  success  median_updates")
  for (samples, it, gm, r, e, g), succ, med in sorted(rows, key=lambda t: -t[1])[:25]:
    print(f"{samples:7s} {it:5d} {gm:5.2f} {r:6.0e} {e:7.1f} {g:10.1f}  {succ:7.3f}  {med:8.1f}")


if __name__ == "__main__":
  main()

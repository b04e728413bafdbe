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
import json

import jax
import jax.numpy as jnp
import numpy as np

from hipexo_jax import defaults, protocol

WINDOW_NOISE = 0.0025
WINDOW_S = 5 * 1.1


def surrogate():
  land = json.loads(defaults.CALIBRATION.read_text())["landscape"]
  peaks, offsets = np.array(land["peak_pct"]), np.array(land["offset_pct"])
  eta = np.array([[np.nan if v is None else v for v in row] for row in land["eta"]])
  for i in range(len(peaks)):  # offsets below a peak are never visited: fill from the right
    for k in range(len(offsets) - 2, -1, -1):
      if np.isnan(eta[i, k]):
        eta[i, k] = eta[i, k + 1]
  return jnp.asarray(peaks), jnp.asarray(offsets), jnp.asarray(eta)


def make_trial(cfg: protocol.ProtocolConfig, n_windows: int):
  peaks, offsets, grid = surrogate()

  def eta_of(timing):
    i = jnp.clip(jnp.searchsorted(peaks, timing[0]) - 1, 0, len(peaks) - 2)
    k = jnp.clip(jnp.searchsorted(offsets, timing[1]) - 1, 0, len(offsets) - 2)
    a = (timing[0] - peaks[i]) / (peaks[i + 1] - peaks[i])
    b = (timing[1] - offsets[k]) / (offsets[k + 1] - offsets[k])
    return ((1 - a) * (1 - b) * grid[i, k] + a * (1 - b) * grid[i + 1, k]
            + (1 - a) * b * grid[i, k + 1] + a * b * grid[i + 1, k + 1])

  def trial(p: protocol.ProtocolParams, key):
    k0, key = jax.random.split(key)
    s = protocol.init(cfg, p, k0)
    s = s.replace(phase=jnp.asarray(protocol.ASSIST))
    def body(s, k):
      k1, k2 = jax.random.split(k)
      eta = eta_of(s.timing) + WINDOW_NOISE * jax.random.normal(k1)
      active = s.phase != protocol.DONE
      s = protocol.on_window(cfg, p, s, eta, s.n_updates * WINDOW_S, k2, do=active)
      return s, None
    s, _ = jax.lax.scan(body, s, jax.random.split(key, n_windows))
    return s.converged, s.n_updates
  return trial


GRID = dict(samples=("all", "window"), lstd_iterations=(1, 3), gamma=(0.3, 0.5, 0.9),
            r_u=(3e-4, 1e-3, 1e-2), explore=(1.0, 2.0, 3.0), gain_range=(0.5, 1.0, 3.0))


def evaluate_grid(trials=400, seed=0, grid=GRID):
  n_windows = int(900 / WINDOW_S)
  rows = []
  for samples, iters in itertools.product(grid["samples"], grid["lstd_iterations"]):
    cfg = protocol.ProtocolConfig(samples=samples, lstd_iterations=iters)
    trial = jax.jit(jax.vmap(jax.vmap(make_trial(cfg, n_windows), in_axes=(None, 0)), in_axes=(0, None)))
    combos = [(samples, iters) + c for c in itertools.product(
        grid["gamma"], grid["r_u"], grid["explore"], grid["gain_range"])]
    ps = [protocol.ProtocolConfig(samples=samples, gamma=gm, r_u=((r, 0.0), (0.0, r)),
                                  explore_std_pct=(e, e), init_gain_low=(-g, -g),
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

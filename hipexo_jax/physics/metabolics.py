"""Metabolic power of the modelled muscles: Umberger et al. (2003, Comput Methods Biomech Biomed
Engin 6:99) as published in Umberger (2010, J R Soc Interface 7:1329), the model Uchida et al.
(2016) and Dembia et al. (2017) costed ideal assistive devices with, written here after OpenSim's
`Umberger2010MuscleMetabolicsProbe` (the version without Bhargava recruitment and without
negative work, i.e. the published one).

Per muscle, in W per kg of muscle, with activation a (static optimization has no excitation
dynamics, so the model's A = excitation = a), slow-twitch ratio r, normalized fibre length
l̃ = l_M / l_opt and velocity v̄ = v_M / l_opt (l_opt/s, shortening negative), f_L the active
force-length multiplier and S = 1.5 (aerobic):

- activation and maintenance heat: ḣ_AM = S a^0.6 (128 (1 − r) + 25), times (0.4 + 0.6 f_L)
  where l̃ > 1;
- shortening heat (v̄ <= 0): ḣ_SL = S a² (min(−α_ST v̄, 100) r − α_FT v̄ (1 − r)); lengthening heat
  (v̄ > 0): ḣ_SL = S a · 0.3 α_ST v̄; both times f_L where l̃ > 1; α_ST = 100 / (v_max / 2.5),
  α_FT = 153 / v_max (v_max = 10 l_opt/s);
- the heat rate ḣ_AM + ḣ_SL is at least 1 W/kg (Umberger et al. 2003, p. 104);
- mechanical work rate: −F_CE v_M / m where the fibre shortens, 0 where it lengthens.

Muscle mass m = F0 / σ · ρ · l_opt (σ = 0.25 MPa, ρ = 1059.7 kg/m³; `muscles.params`). The sum over
the twelve modelled muscles is the metabolic power this simulation can see: no basal rate, no
ankle, trunk or arm muscles, no frontal-plane hip muscles (what that leaves out:
docs/muscles.md).
"""

import jax.numpy as jnp

from hipexo_jax.physics.muscles import V_MAX, LegMuscles, MuscleParams, force_length

AEROBIC = 1.5
ALPHA_ST = 100.0 / (V_MAX / 2.5)  # W/kg per (l_opt/s)
ALPHA_FT = 153.0 / V_MAX
MAX_SLOW_SHORTENING = 100.0  # W/kg: the cap on the slow-twitch shortening heat
MIN_HEAT = 1.0  # W/kg


def heat_and_work(p: MuscleParams, m: LegMuscles):
  """(heat rate, mechanical work rate), each (6,) W per kg of muscle (module docstring)."""
  return rates(p, m.activation, m.fibers.length_norm, m.fiber_velocity_m_s, m.fiber_force_n)


def rates(p: MuscleParams, a, lt, fiber_velocity_m_s, fiber_force_n):
  """(heat rate, mechanical work rate) W per kg of muscle, per muscle, from the activation `a`
  (the model's A), normalized fibre length `lt`, fibre velocity (m/s, lengthening +) and
  contractile force (N): the arrays behind `heat_and_work`, for any set of muscles."""
  fl = jnp.where(lt > 1.0, force_length(lt), 1.0)
  v = fiber_velocity_m_s / p.optimal_fiber_m  # l_opt/s, shortening negative
  r = p.slow_twitch
  base = 128.0 * (1.0 - r) + 25.0
  am = AEROBIC * a ** 0.6 * base * jnp.where(lt > 1.0, 0.4 + 0.6 * fl, 1.0)
  short = jnp.minimum(-ALPHA_ST * v, MAX_SLOW_SHORTENING) * r - ALPHA_FT * v * (1.0 - r)
  sl = jnp.where(v <= 0.0, AEROBIC * a ** 2 * short, AEROBIC * a * 0.3 * ALPHA_ST * v) * fl
  heat = jnp.maximum(am + sl, MIN_HEAT)
  work = jnp.where(v <= 0.0, -fiber_force_n * fiber_velocity_m_s, 0.0) / p.mass_kg
  return heat, work


def power_w(p: MuscleParams, m: LegMuscles):
  """Metabolic power of one leg's muscles, W: Σ (heat + work) · m."""
  heat, work = heat_and_work(p, m)
  return jnp.sum((heat + work) * p.mass_kg)

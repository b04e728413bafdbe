"""Population statistics against closed forms and definitions (`report.stats`)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from hipexo_jax.report import stats


@pytest.mark.parametrize("k,n", [(0, 8), (5, 10), (243, 256), (256, 256), (1, 1)])
def test_wilson_interval_is_the_score_interval(k, n):
  """Wilson's score interval written out (z = Φ⁻¹(0.975)): centre (p + z²/2n)/(1 + z²/n), half-width
  z √(p(1 − p)/n + z²/4n²)/(1 + z²/n)."""
  z = 1.959963984540054
  p = k / n
  c = (p + z * z / (2 * n)) / (1 + z * z / n)
  h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
  np.testing.assert_allclose(stats.wilson(k, n), (c - h, c + h), rtol=1e-9)
  assert all(math.isnan(x) for x in stats.wilson(0, 0))


def test_paired_comparison_against_closed_forms():
  """`paired` on scripted outcomes: McNemar's exact p is 2 · 0.5^k when every discordant pair goes
  one way; the conditional interval's end is the Clopper–Pearson bound (α/2)^(1/k) mapped to
  (g + l)/n · (2θ − 1); balanced discordance gives p = 1 and an interval symmetric about 0;
  Wilcoxon's exact p for 5 positive differences is 2 / 2^5."""
  base = np.array([1, 1, 0, 0, 0, 0], bool)
  new = np.array([1, 1, 1, 1, 1, 0], bool)
  r = stats.paired(base, new, [10.0, 20, np.nan, np.nan, np.nan, np.nan], [12.0, 18, 5, 5, 5, np.nan])
  assert (r["gained"], r["lost"], r["subjects"]) == (3, 0, 6)
  assert r["difference"] == pytest.approx(0.5)
  assert r["p_mcnemar"] == pytest.approx(2 * 0.5 ** 3)
  np.testing.assert_allclose(r["difference_ci95"], (3 / 6 * (2 * 0.025 ** (1 / 3) - 1), 0.5), rtol=1e-6)
  assert r["time_both_converged"] == 2 and r["median_time_difference_s"] == pytest.approx(0.0)
  assert stats.paired(new, base)["difference_ci95"] == pytest.approx((-0.5, -3 / 6 * (2 * 0.025 ** (1 / 3) - 1)))
  bal = stats.paired(np.array([1, 1, 0, 0, 1], bool), np.array([0, 0, 1, 1, 1], bool))
  assert bal["p_mcnemar"] == pytest.approx(1.0) and bal["difference"] == 0.0
  assert bal["difference_ci95"][0] == pytest.approx(-bal["difference_ci95"][1])
  same = stats.paired(base, base)
  assert same["p_mcnemar"] == 1.0 and same["difference_ci95"] == (0.0, 0.0)
  ones = np.ones(5, bool)
  w = stats.paired(ones, ones, np.zeros(5), np.arange(1.0, 6.0))
  assert w["p_wilcoxon_time"] == pytest.approx(2 / 2 ** 5) and w["median_time_difference_s"] == 3.0
  with pytest.raises(ValueError, match="converged"):
    stats.paired(base, new[:5])


def _holm_by_definition(p):
  """Holm (1979): the k-th smallest p (1-based) becomes max over j <= k of min(1, (m − j + 1) p_(j))."""
  m = len(p)
  order = sorted(range(m), key=lambda i: (p[i], i))
  out, running = [0.0] * m, 0.0
  for j, i in enumerate(order):
    running = max(running, min(1.0, (m - j) * p[i]))
    out[i] = running
  return out


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.0, 1.0, allow_nan=False), min_size=1, max_size=25))
def test_holm_is_its_definition(p):
  assert stats.holm(p) == pytest.approx(_holm_by_definition(p), abs=1e-12)


def test_holm_family_by_hand():
  assert stats.holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
  fam = [{"p_mcnemar": 0.01, "p_wilcoxon_time": None}, {"p_mcnemar": 0.04, "p_wilcoxon_time": 0.01}]
  stats.adjust_family(fam)
  assert [c["p_holm"] for c in fam] == pytest.approx([0.02, 0.04])
  assert [c["p_holm_time"] for c in fam] == pytest.approx([1.0, 0.02])


def test_paired_studies_refuse_different_subjects():
  import xarray as xr

  ds = xr.Dataset(
    {
      "converged": (("subject",), np.array([1, 0, 1])),
      "assisted_time_s": (("subject",), np.array([1.0, 2, 3])),
      "body_mass_kg": (("subject",), np.array([70.0, 80, 90])),
    },
    coords={"subject": [0, 1, 2]},
  )
  r = stats.paired_studies(ds, ds)
  assert r["gained"] == r["lost"] == 0 and r["subjects"] == 3
  with pytest.raises(ValueError, match="same subjects"):
    stats.paired_studies(ds, ds.assign(body_mass_kg=ds["body_mass_kg"] + 1.0))


def test_hold_time_is_the_first_run_of_the_stopping_rule():
  """Records (subject, update): the first run of 3 in-tolerance updates at or after `after_s`."""
  t = np.arange(1.0, 9.0)[None].repeat(2, 0)
  eta = np.array([[0.3, 0.16, 0.16, 0.16, 0.3, 0.16, 0.16, 0.16], [0.16, 0.16, 0.3, 0.16, 0.16, 0.3, 0.16, 0.3]])
  np.testing.assert_array_equal(stats.hold_time(t, eta, 0.16, 0.01, 3), [4.0, np.nan])
  np.testing.assert_array_equal(stats.hold_time(t, eta, 0.16, 0.01, 3, after_s=3.0), [8.0, np.nan])

"""The Fig. 5 power analysis: variance components and the seeds a difference needs."""

import statistics

import numpy as np
import pytest

from preco_jax.active import power


def test_components_recover_the_variances_a_random_effects_sample_was_drawn_with():
    rng = np.random.default_rng(0)
    s, n = 400, 50
    r = 100 + rng.normal(0, 30, (s, 1)) + rng.normal(0, 80, (s, n))
    c = power.components(r)
    assert c.num_seeds == s and c.num_episodes == n
    assert c.between == pytest.approx(30**2, rel=0.2) and c.within == pytest.approx(80**2, rel=0.03)
    assert c.mean == pytest.approx(100, abs=3)


def test_seeds_needed_is_the_smallest_count_that_meets_the_power_condition():
    a = power.Components(700.0, 500.0**2, 300.0**2, 3, 12)
    b = power.Components(150.0, 250.0**2, 100.0**2, 3, 12)
    z = statistics.NormalDist().inv_cdf(0.975) + statistics.NormalDist().inv_cdf(0.8)
    for e in (1, 12, 200):
        s = power.seeds_needed(a, b, 550.0, e)
        assert z * np.sqrt(power.variance_of_mean(a, s, e) + power.variance_of_mean(b, s, e)) <= 550
        assert (
            z * np.sqrt(power.variance_of_mean(a, s - 1, e) + power.variance_of_mean(b, s - 1, e))
            > 550
        )
    counts = [power.seeds_needed(a, b, 550.0, e) for e in (1, 12, 200)]
    assert counts == sorted(counts, reverse=True)  # more episodes never need more seeds
    # equal variances, no within-seed noise: the textbook n = 2 (z_a + z_b)^2 sigma^2 / d^2
    c = power.Components(0.0, 1.0, 0.0, 3, 1)
    assert power.seeds_needed(c, c, 0.5, 1) == int(np.ceil(2 * z**2 / 0.25))
    assert power.seeds_needed(a, b, 1e-3, 12) is None  # beyond max_seeds


def test_from_seed_means_and_the_table_compare_against_the_reference():
    comps = {
        "AxEnt": power.from_seed_means([10.0, 1450.0, 855.0], 12),
        "IndNoise": power.from_seed_means([470.0, 0.0, 15.0], 12),
    }
    t = power.table(comps, "AxEnt", [12, 50])
    assert set(t) == {"IndNoise"} and t["IndNoise"]["difference"] == pytest.approx(610.0)
    assert t["IndNoise"]["seeds"][0] > 3  # three seeds cannot resolve this spread
    assert t["IndNoise"]["seeds"][1] == t["IndNoise"]["seeds"][0]  # no within-seed part known
    with pytest.raises(ValueError, match=r"rewards \[S >= 2, N >= 2\]"):
        power.components(np.zeros((1, 5)))

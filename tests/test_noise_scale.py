import numpy as np

from hippoloc.estimation.noise_scale import NoiseScale


def test_the_scale_matches_the_innovations_and_never_shrinks_the_stated_noise():
    rng = np.random.default_rng(4)
    ns = NoiseScale()
    for _ in range(400):                      # innovations 3x the stated sigma, HPH' small
        ns.observe(rng.normal(0, 3e-6), 1e-14, 1e-6)
    assert 7.0 < ns.scale < 11.5, ns.scale   # variance factor ~9
    assert abs(ns.sigma(1e-6) - 3e-6) < 0.4e-6
    calm = NoiseScale()
    for _ in range(400):                      # innovations smaller than stated: left at 1
        calm.observe(rng.normal(0, 0.5e-6), 1e-14, 1e-6)
    assert calm.scale == 1.0
    # what the filter already expects (HPH') is not counted twice
    lagging = NoiseScale()
    for _ in range(400):
        lagging.observe(rng.normal(0, 3e-6), 9e-12, 1e-6)
    assert lagging.scale < 2.5          # (ignoring HPH' it would be ~9)

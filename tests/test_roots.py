"""evade.roots against what it replaces in the replay: scipy.optimize.brentq, the same root bit
for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq as scipy_brentq

from evade.roots import brentq


def test_brentq_takes_scipys_steps():
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(200):
        c, e = rng.normal(), rng.uniform(0.5, 3.0)

        def f(a, c=c, e=e):
            return math.sin(a * e) - 0.5 * c + 0.1 * a ** 3
        if math.copysign(1.0, f(-3.0)) == math.copysign(1.0, f(3.0)):
            continue
        for xtol in (1e-12, 1e-6):
            assert brentq(f, -3.0, 3.0, xtol=xtol) == scipy_brentq(f, -3.0, 3.0, xtol=xtol)
            checked += 1
    assert checked > 100


def test_brentq_ends_and_no_bracket():
    assert brentq(lambda x: x - 1.0, 1.0, 2.0) == 1.0
    assert brentq(lambda x: x - 2.0, 1.0, 2.0) == 2.0
    assert brentq(lambda x: x * x - 2.0, 0.0, 2.0, xtol=1e-14) == pytest.approx(math.sqrt(2.0), abs=1e-14)
    with pytest.raises(ValueError, match="opposite signs"):
        brentq(lambda x: x * x + 1.0, -1.0, 1.0)

"""Tests of znsac.scores: D4RL's references and the normalized score."""

from __future__ import annotations

import numpy as np
import pytest

from znsac import scores
from znsac.errors import ConfigError, DataError


class TestReferences:
    def test_values_from_d4rl_infos(self):
        # d4rl/infos.py REF_MIN_SCORE / REF_MAX_SCORE, '<env>-random-v0' (copied to v1/v2).
        assert scores.D4RL_REF_SCORES == {
            "hopper": (-20.272305, 3234.3),
            "halfcheetah": (-280.178953, 12135.0),
            "walker2d": (1.629008, 4592.3),
            "ant": (-325.6, 3879.7),
        }


class TestNormalizedScore:
    def test_worked_values(self):
        # 100 * (R - min) / (max - min) with min = -10, max = 90 (range 100):
        # R = -10 -> 0; R = 90 -> 100; R = 40 -> 50; R = -60 -> -50; R = 140 -> 150.
        assert scores.normalized_score(-10.0, -10.0, 90.0) == 0.0
        assert scores.normalized_score(90.0, -10.0, 90.0) == 100.0
        assert scores.normalized_score(40.0, -10.0, 90.0) == 50.0
        assert scores.normalized_score(-60.0, -10.0, 90.0) == -50.0
        assert scores.normalized_score(140.0, -10.0, 90.0) == 150.0

    def test_float_in_float_out(self):
        out = scores.normalized_score(40, -10, 90)
        assert isinstance(out, float) and out == 50.0
        assert isinstance(scores.normalized_score(np.float32(40), -10, 90), float)

    def test_arrays_keep_shape(self):
        out = scores.normalized_score(np.array([[-10.0, 40.0], [90.0, 140.0]]), -10.0, 90.0)
        assert out.dtype == np.float64 and out.shape == (2, 2)
        np.testing.assert_array_equal(out, [[0.0, 50.0], [100.0, 150.0]])
        np.testing.assert_array_equal(scores.normalized_score([40.0], -10.0, 90.0), [50.0])

    @pytest.mark.parametrize("ref_min, ref_max", [(1.0, 1.0), (np.nan, 1.0), (0.0, np.inf)])
    def test_bad_references(self, ref_min, ref_max):
        with pytest.raises(ConfigError, match="ref_min=.*ref_max="):
            scores.normalized_score(1.0, ref_min, ref_max)


class TestD4rlNormalizedScore:
    @pytest.mark.parametrize("env", sorted(scores.D4RL_REF_SCORES))
    def test_zero_at_min_hundred_at_max(self, env):
        ref_min, ref_max = scores.D4RL_REF_SCORES[env]
        assert scores.d4rl_normalized_score(env, ref_min) == 0.0
        assert scores.d4rl_normalized_score(env, ref_max) == pytest.approx(100.0, abs=1e-12)

    def test_worked_hopper(self):
        # hopper range: 3234.3 - (-20.272305) = 3254.572305. The midpoint
        # (-20.272305 + 3234.3) / 2 = 1607.0138475 scores 100 * 1627.2861525 / 3254.572305 = 50.
        mid = (-20.272305 + 3234.3) / 2
        assert scores.d4rl_normalized_score("hopper", mid) == pytest.approx(50.0, abs=1e-12)
        # A return of 3000: 100 * 3020.272305 / 3254.572305 = 92.800897...
        assert scores.d4rl_normalized_score("hopper", 3000.0) == pytest.approx(92.800897, abs=1e-6)

    def test_worked_halfcheetah_array(self):
        # halfcheetah range 12135 + 280.178953 = 12415.178953;
        # R = 5000: 100 * 5280.178953 / 12415.178953 = 42.530027...
        out = scores.d4rl_normalized_score("halfcheetah", np.array([5000.0, -280.178953]))
        np.testing.assert_allclose(out, [42.530027, 0.0], atol=1e-6)

    @pytest.mark.parametrize("name", ["Hopper-v5", "hopper-medium-v2", "znsac-hopper-medium-v5",
                                      "hopper_medium_replay-v2"])
    def test_names_read_for_their_env(self, name):
        assert scores.d4rl_normalized_score(name, 3234.3) == pytest.approx(100.0)

    def test_unknown_env(self):
        with pytest.raises(DataError, match="env 'humanoid': no D4RL reference scores; allowed: "
                                            "hopper, halfcheetah, walker2d, ant"):
            scores.d4rl_normalized_score("humanoid", 1.0)

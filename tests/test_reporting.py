"""The statistics every benchmark table reports, checked against SciPy, and the reading of LeRobot 0.7's
``eval_info.json`` layout."""

import json

import pytest
from scipy import stats

from lerobot_dmpo import reporting


@pytest.mark.parametrize("k, n", [(0, 10), (3, 10), (95, 100), (100, 100), (286, 300)])
def test_wilson_interval_matches_scipy(k, n):
    want = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    lo, hi = reporting.wilson_interval(k, n)
    assert lo == pytest.approx(want.low, abs=2e-4) and hi == pytest.approx(want.high, abs=2e-4)
    assert 0.0 <= lo <= k / n <= hi <= 1.0


@pytest.mark.parametrize("only_b, only_a", [(13, 4), (13, 1), (0, 0), (5, 5), (0, 7), (28, 10)])
def test_mcnemar_exact_is_the_two_sided_binomial_test_of_the_discordant_episodes(only_b, only_a):
    n = only_a + only_b
    want = 1.0 if n == 0 else stats.binomtest(only_b, n, 0.5).pvalue
    assert reporting.mcnemar_exact(only_b, only_a) == pytest.approx(want, rel=1e-9)
    assert reporting.mcnemar_exact(only_b, only_a) == reporting.mcnemar_exact(only_a, only_b)  # symmetric


def test_mcnemar_exact_refuses_a_negative_count():
    with pytest.raises(ValueError, match="discordant counts"):
        reporting.mcnemar_exact(-1, 3)


def test_read_eval_info_keeps_per_episode_successes_aligned_with_their_seeds(tmp_path):
    per_episode = [{"episode_ix": i, "sum_reward": 1.0, "success": i % 3 != 0, "seed": 1_000_000 + i}
                   for i in range(6)]
    info = {"per_task": [{"task_group": "T", "task_id": 0, "metrics": {"per_episode": per_episode}}],
            "overall": {"pc_success": 100 * 4 / 6, "n_episodes": 6, "avg_sum_reward": 1.0}}
    (tmp_path / "eval_info.json").write_text(json.dumps(info))
    got = reporting.read_eval_info(tmp_path)
    assert got["env_seeds"] == [1_000_000 + i for i in range(6)]
    assert got["episode_successes"] == [False, True, True, False, True, True]
    assert got["successes"] == 4 and got["n_episodes"] == 6
    assert got["success_rate"] == pytest.approx(4 / 6)

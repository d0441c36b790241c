"""The report's verdicts follow the interval rule: no claim holds on one number per side."""

import numpy as np

from pact.reproduce.render import Side, Tally, beats, one_run_verdict, side


def _result(ate: list[float]) -> dict:
    """A stored H1 cell as the pipeline writes it now: the mean and the per-trajectory values."""
    return {"value": float(np.mean(ate)), "eval": {"ate_m": float(np.mean(ate)), "per_trajectory": {"ate_m": ate}}}


def test_a_claim_holds_only_where_every_cells_interval_says_so():
    rng = np.random.default_rng(0)
    base = rng.uniform(1, 3, 30)
    scratch = side(_result(list(base)), "ate_m")
    pact = side(_result(list(base - 0.4 + rng.normal(0, 0.1, 30))), "ate_m")
    tally = Tally()
    tally.add(beats(pact, scratch))
    assert tally.verdict() == "**holds**"
    tally.add(beats(Side(pact.value, list(base + rng.normal(0, 0.3, 30))), scratch))  # a cell within the noise
    assert tally.verdict() == "**inconclusive** (1 of 2 cells holds; 1 of 2 cells inconclusive)"
    worse = Tally()
    worse.add(beats(scratch, pact))
    assert worse.verdict() == "**contradicted**"


def test_one_number_per_side_is_inconclusive_and_says_which_way_it_points():
    paper = Tally()
    paper.add(beats(0.8, 1.2))  # the paper's table: PACT F 0.8 vs Scratch F 1.2, no intervals
    paper.add(beats(1.5, 1.2))
    assert paper.verdict() == ("**inconclusive** (no intervals: one number per cell; the claimed way in 1 of 2)")
    stored = Tally()  # results stored before per-trajectory values were kept
    stored.add(beats(side({"value": 0.5, "eval": {"ate_m": 0.5}}, "ate_m"), side(_result([1.0, 2.0]), "ate_m")))
    stored.add(None)
    assert "no intervals" in stored.verdict() and "1 cells pending" in stored.verdict()
    assert one_run_verdict(True).startswith("**inconclusive**") and Tally().verdict() == "not measured"


def test_the_prompting_offset_counts_only_the_course_after_the_prompt():
    from pact.reproduce.prompting import PROMPT_STEPS, lateral_after_prompt

    turn = [(np.sin(a) * 2, (1 - np.cos(a)) * 2, a) for a in np.linspace(0, np.pi / 2, PROMPT_STEPS + 1)]
    end = np.array(turn[-1])
    straight_on = [end + [0.0, 0.2 * i, 0.0] for i in range(1, 11)]  # then straight along the new heading (+y)
    poses = np.array(turn + straight_on)
    assert lateral_after_prompt(poses) < 1e-9
    bending = np.array(turn + [end + [-0.05 * i * i, 0.2 * i, 0.0] for i in range(1, 11)])
    assert lateral_after_prompt(bending) > 0.5
    assert lateral_after_prompt(poses[: PROMPT_STEPS + 1]) is None  # crashed before the policy drove

"""The paper's orderings tested on result files: both paired tests, the verdicts, the ratio and the markdown."""

from __future__ import annotations

import pytest

from limt_lerobot.evaluation.comparison import (
    PAPER_TABLE,
    compare,
    comparison_markdown,
    mcnemar,
    paired_t,
    paper_orderings,
)

TASKS = ["open_drawer", "turn_on_led"]


def run(seed: int, successes: dict[str, list[bool]]) -> dict:
    """A result file's shape: the final evaluation on the test instructions."""
    per_task = {t: sum(v) / len(v) for t, v in successes.items()}
    final = {
        "per_task": per_task,
        "multi_task": sum(per_task.values()) / len(per_task),
        "successes": successes,
    }
    return {"seed": seed, "final": final, "final_by_set": {"test": final}}


def test_paired_t_matches_the_hand_computed_statistic():
    # differences 0.4, 0.4, 0.29: mean 0.3633, sd 0.0635, t = 9.909 with 2 dof -> one-sided p = 0.00502
    got = paired_t([0.5, 0.52, 0.49], [0.1, 0.12, 0.2])
    assert got["n"] == 3 and got["diff"] == pytest.approx(0.36333, abs=1e-4)
    assert got["p"] == pytest.approx(0.005016, abs=1e-5)
    assert paired_t([0.5], [0.1])["p"] is None  # one seed: no test
    assert paired_t([0.3, 0.3], [0.1, 0.1])["p"] == 0.0  # identical differences
    assert paired_t([0.1, 0.2], [0.3, 0.5])["p"] > 0.5  # the other direction


def test_mcnemar_counts_only_discordant_pairs():
    got = mcnemar([True, True, True, False, True], [False, False, True, True, True])
    assert (got["only_a"], got["only_b"]) == (2, 1)
    assert got["p"] == pytest.approx(0.5)  # P(X >= 2), X ~ Bin(3, 1/2)
    assert mcnemar([True] * 10, [False] * 10)["p"] == pytest.approx(2**-10)
    assert mcnemar([True, False], [True, False])["p"] == 1.0
    with pytest.raises(ValueError, match="differ in number"):
        mcnemar([True], [True, False])


def test_orderings_follow_the_paper_chain_over_the_methods_present():
    assert paper_orderings(["LIMT", "LIMT:nl", "MT-SAC:raw", "LC-BC"]) == [
        ("LIMT", "LIMT:nl"),
        ("LIMT:nl", "MT-SAC:raw"),
        ("LIMT", "MT-SAC:raw"),
    ]
    assert paper_orderings(["LC-BC"]) == []


def test_verdicts_read_the_seed_test_and_the_ratio_is_the_means():
    good = [True] * 8 + [False] * 2
    bad = [True] * 2 + [False] * 8
    methods = {
        "LIMT": [run(s, {t: good for t in TASKS}) for s in range(3)],
        # below LIMT on every seed, but by varying amounts: a significant ordering
        "LIMT:nl": [run(s, {t: bad[: 10 - s] + [s > 0] * s for t in TASKS}) for s in range(3)],
        # above LIMT:nl on one seed only: not significant
        "MT-SAC:raw": [
            run(0, {t: [False] * 10 for t in TASKS}),
            run(1, {t: [False] * 10 for t in TASKS}),
            run(2, {t: good for t in TASKS}),
        ],
    }
    comp = compare(methods, TASKS, "test")
    verdict = {(t["a"], t["b"]): t["verdict"] for t in comp["orderings"]}
    assert verdict[("LIMT", "LIMT:nl")] == "holds"
    assert verdict[("LIMT:nl", "MT-SAC:raw")] == "same direction, not significant"
    assert verdict[("LIMT", "MT-SAC:raw")] == "same direction, not significant"
    first = comp["orderings"][0]["over_rollouts"]
    assert first["pairs"] == 3 * 2 * 10 and first["only_a"] > first["only_b"]
    r = comp["ratio"]
    assert r["ratio"] == pytest.approx(0.8 / (0.8 / 3)) and r["paper"] == pytest.approx(52.12 / 22.50)

    table = {m: {"multi_task": {"mean": 0.5, "std": 0.1, "n": 3}} for m in methods}
    md = "\n".join(comparison_markdown(comp, table, "limt_playtable"))
    assert "| method | paper (CALVIN D) | ours (limt_playtable, mean ± std) | seeds |" in md
    assert "| LIMT | 52.12 | 50.0 ± 10.0 | 3 |" in md
    assert "| LIMT:nlac | 27.15 | - | 0 |" in md  # the paper's rows are kept even where we have no run
    assert "LIMT / MT-SAC:raw: **3.0x**" in md and "holds" in md
    assert set(PAPER_TABLE) <= {line.split(" | ")[0].lstrip("| ") for line in md.splitlines() if "|" in line}


def test_a_negative_mean_is_reversed_only_where_the_other_direction_is_significant():
    def rate(k):  # k successes out of 10 on every task
        return {t: [True] * k + [False] * (10 - k) for t in TASKS}

    methods = {
        "LIMT": [run(s, rate(k)) for s, k in enumerate((2, 3, 2))],
        # above LIMT on every seed by a steady margin: B > A is significant
        "LIMT:nlac": [run(s, rate(k)) for s, k in enumerate((6, 8, 6))],
        # above LIMT on average, below it on one seed: B > A is not significant
        "LIMT:nl": [run(s, rate(k)) for s, k in enumerate((9, 1, 6))],
    }
    tests = {(t["a"], t["b"]): t for t in compare(methods, TASKS, "test")["orderings"]}
    assert tests[("LIMT", "LIMT:nlac")]["over_seeds"]["diff"] < 0
    assert tests[("LIMT", "LIMT:nlac")]["verdict"] == "reversed"
    assert tests[("LIMT:nlac", "LIMT:nl")]["over_seeds"]["diff"] > 0
    assert tests[("LIMT:nlac", "LIMT:nl")]["verdict"] == "same direction, not significant"
    nl = compare({"LIMT": methods["LIMT"], "LIMT:nl": methods["LIMT:nl"]}, TASKS, "test")["orderings"]
    assert nl[0]["over_seeds"]["diff"] < 0 and nl[0]["verdict"] == "other direction, not significant"


def test_one_paired_seed_is_left_untested():
    methods = {
        "LIMT": [run(0, {t: [True] * 4 for t in TASKS}), run(1, {t: [True] * 4 for t in TASKS})],
        "MT-SAC:raw": [run(0, {t: [False] * 4 for t in TASKS})],
    }
    (test,) = compare(methods, TASKS, "test")["orderings"]
    assert test["seeds"] == [0] and test["verdict"] == "untested (1 paired seed)"
    assert test["over_rollouts"]["only_a"] == 8 and test["over_rollouts"]["p"] == pytest.approx(2**-8)


def test_unmatched_rollouts_are_refused():
    methods = {
        "LIMT": [run(0, {t: [True] * 4 for t in TASKS})],
        "MT-SAC:raw": [run(0, {t: [True] * 3 for t in TASKS})],
    }
    with pytest.raises(ValueError, match="same start states"):
        compare(methods, TASKS, "test")


def test_the_controls_are_tested_where_both_methods_ran_and_rendered_with_their_question():
    good, some = [True] * 8 + [False] * 2, [True] * 5 + [False] * 5
    methods = {
        "LIMT": [run(s, {t: good for t in TASKS}) for s in range(2)],
        "BC control": [run(s, {t: some[: 9 + s] + [False] * (1 - s) for t in TASKS}) for s in range(2)],
        "LIMT:paper": [run(s, {t: good for t in TASKS}) for s in range(2)],  # ties LIMT
        "MT-SAC:raw": [],  # no finished run: neither an ordering nor a control
    }
    comp = compare(methods, TASKS, "test")
    controls = {(t["a"], t["b"]): t for t in comp["controls"]}
    assert set(controls) == {("LIMT", "BC control"), ("LIMT", "LIMT:paper")}
    assert controls[("LIMT", "BC control")]["verdict"] == "holds"
    assert controls[("LIMT", "LIMT:paper")]["verdict"] == "tie"
    assert controls[("LIMT", "BC control")]["over_rollouts"]["only_a"] == 2 * 2 * 3
    table = {m: {"multi_task": {"mean": 0.5, "std": 0.1, "n": 2}} for m in methods if methods[m]}
    md = "\n".join(comparison_markdown(comp, table, "calvin"))
    assert "## The controls: why LIMT wins" in md
    assert "| does imagination add anything over cloning on LIMT's tokens? | LIMT > BC control | 2 |" in md
    assert "LIMT:nl" not in md.split("## The controls")[1]  # no run, no row


def test_a_paper_row_is_read_by_the_method_the_experiment_maps_it_to():
    # "LIMT" here is the project's variant; the paper's recipe is "LIMT:paper", which the paper's LIMT row maps to
    good, some = [True] * 8 + [False] * 2, [True] * 5 + [False] * 5
    methods = {
        "LIMT": [run(s, {t: good for t in TASKS}) for s in range(2)],
        "LIMT:paper": [run(s, {t: some for t in TASKS}) for s in range(2)],
        "MT-SAC:raw": [run(s, {t: [False] * 10 for t in TASKS}) for s in range(2)],
    }
    assert paper_orderings(list(methods), {"LIMT": "LIMT:paper"}) == [("LIMT:paper", "MT-SAC:raw")]
    comp = compare(methods, TASKS, "test", {"LIMT": "LIMT:paper"})
    assert [(t["a"], t["b"]) for t in comp["orderings"]] == [("LIMT:paper", "MT-SAC:raw")]
    assert comp["ratio"]["a"] == "LIMT:paper" and comp["ratio"]["limt"] == pytest.approx(0.5)
    table = {m: {"multi_task": {"mean": 0.5, "std": 0.1, "n": 2}} for m in methods}
    md = "\n".join(comparison_markdown(comp, table, "calvin"))
    assert "| LIMT:paper | 52.12 (the paper's LIMT) | 50.0 ± 10.0 | 2 |" in md
    assert "| LIMT | - | 50.0 ± 10.0 | 2 |" in md  # the namesake no longer borrows the paper's figure
    assert "LIMT:paper / MT-SAC:raw: **undefined (MT-SAC:raw scores 0)**" in md
    # without the map, the namesake stands for the row (the default every other experiment keeps)
    assert compare(methods, TASKS, "test")["orderings"][0]["a"] == "LIMT"
    with pytest.raises(KeyError, match="not rows of the paper's table"):
        compare(methods, TASKS, "test", {"LIMT:best": "LIMT"})
    with pytest.raises(ValueError, match="two of the paper's rows"):
        compare(methods, TASKS, "test", {"LIMT:nl": "LIMT"})

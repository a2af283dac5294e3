"""The paper's claims tested on an experiment's result files: orderings, the LIMT / MT-SAC:raw ratio.

Two paired tests per ordering "A > B", both one-sided, both on the main table's instruction set:

- **over seeds**: the paired t-test on the per-seed multi-task success difference. Seeds pair because a seed
  fixes the data order, the initialisation and the evaluation start states of every method. This is the test
  that counts training randomness, and so the one a verdict reads.
- **over rollouts**: the exact McNemar test on rollouts matched by (seed, task, start state), which every
  method shares. It conditions on the trained policies, so it says whether the difference is more than
  evaluation noise for these networks, not whether it would survive retraining.

The verdict reads the seed test both ways: "holds" (A > B significant), "reversed" (B > A significant), "same
direction, not significant" or "other direction, not significant" by the sign of the mean difference, "tie",
or "untested" with fewer than two paired seeds.

Pure functions of the result dicts that ``limt experiment`` writes (``results/<tier>/<method>/seed<k>.json``).
"""

from __future__ import annotations

import numpy as np
from scipy import stats

# Table 1 of the paper: CALVIN D, multi-task success (%).
PAPER_TABLE = {
    "MT-SAC:raw": 22.50,
    "MT-SAC:token": 22.99,
    "LIMT:nl": 24.01,
    "LIMT:nlac": 27.15,
    "LIMT": 52.12,
}
# The paper's ordering, best first.
PAPER_ORDER = ("LIMT", "LIMT:nlac", "LIMT:nl", "MT-SAC:token", "MT-SAC:raw")
# The controls that say why LIMT wins: "A > B" and the question a win answers. Each is tested when both
# methods have finished runs, with the same two tests as the paper's orderings.
CONTROL_QUESTIONS = (
    ("LIMT", "BC control", "does imagination add anything over cloning on LIMT's tokens?"),
    ("LIMT", "LIMT:nl", "does language add anything over task ids (world model and actor-critic)?"),
    ("LIMT", "LIMT:nlac", "does language add anything over task ids in the actor-critic?"),
    ("LIMT", "LIMT:paper", "does the instruction front-end (snap + prototype) add anything?"),
    ("LIMT:paper", "LIMT:nl", "does the paper's LIMT (the instruction's own embedding) beat task ids?"),
    (
        "BC control",
        "BC control:frames",
        "do the BC control's frames per update (about 8x the baselines') matter?",
    ),
    (
        "BC control:frames",
        "LC-BC",
        "at the baselines' frames per update, do LIMT's frozen tokens beat a conv encoder?",
    ),
)
SIGNIFICANCE = 0.05


def paired_t(a: list[float], b: list[float]) -> dict:
    """One-sided paired t-test of mean(a - b) > 0. ``p`` is None with fewer than two pairs."""
    d = np.asarray(a, float) - np.asarray(b, float)
    out = {"n": int(len(d)), "diff": float(d.mean()) if len(d) else float("nan"), "p": None}
    if len(d) < 2:
        return out
    if float(d.std(ddof=1)) == 0.0:  # identical differences: t is infinite (or undefined at 0)
        out["p"] = 0.0 if out["diff"] > 0 else 1.0
    else:
        out["p"] = float(stats.ttest_rel(a, b, alternative="greater").pvalue)
    return out


def mcnemar(a: list[bool], b: list[bool]) -> dict:
    """Exact one-sided McNemar test that matched outcomes ``a`` succeed more often than ``b``."""
    if len(a) != len(b):
        raise ValueError(f"matched rollouts differ in number: {len(a)} and {len(b)}")
    only_a = sum(1 for x, y in zip(a, b) if x and not y)
    only_b = sum(1 for x, y in zip(a, b) if y and not x)
    n = only_a + only_b
    p = stats.binomtest(only_a, n, alternative="greater").pvalue if n else 1.0
    return {"pairs": len(a), "only_a": only_a, "only_b": only_b, "p": float(p)}


def _final(run: dict, which: str | None) -> dict:
    return run["final_by_set"][which] if which else run["final"]


def _matched_rollouts(ra: dict, rb: dict, tasks) -> tuple[list[bool], list[bool]]:
    a, b = [], []
    for t in tasks:
        sa, sb = ra.get("successes", {}).get(t), rb.get("successes", {}).get(t)
        if sa is None or sb is None or len(sa) != len(sb):
            raise ValueError(
                f"task {t!r}: the two runs' rollouts do not match ({None if sa is None else len(sa)} and "
                f"{None if sb is None else len(sb)}); a paired test needs the same start states"
            )
        a += list(sa)
        b += list(sb)
    return a, b


def ordering_test(runs_a: list[dict], runs_b: list[dict], tasks, which: str | None) -> dict:
    """Both paired tests of "A > B" on the seeds both methods finished, and the verdict."""
    by_a, by_b = {d["seed"]: d for d in runs_a}, {d["seed"]: d for d in runs_b}
    seeds = sorted(set(by_a) & set(by_b))
    fa = [_final(by_a[s], which) for s in seeds]
    fb = [_final(by_b[s], which) for s in seeds]
    sa, sb = [f["multi_task"] for f in fa], [f["multi_task"] for f in fb]
    seed_test = paired_t(sa, sb)
    ra, rb = [], []
    for x, y in zip(fa, fb):
        u, v = _matched_rollouts(x, y, tasks)
        ra += u
        rb += v
    roll = mcnemar(ra, rb)
    if seed_test["p"] is None:
        verdict = f"untested ({_plural(len(seeds), 'paired seed')})"
    elif seed_test["p"] < SIGNIFICANCE:
        verdict = "holds"
    elif seed_test["diff"] > 0:
        verdict = "same direction, not significant"
    elif seed_test["diff"] < 0:
        # "reversed" only where B > A is itself significant; a negative mean alone is seed noise as often
        verdict = "reversed" if paired_t(sb, sa)["p"] < SIGNIFICANCE else "other direction, not significant"
    else:
        verdict = "tie"
    return {"seeds": seeds, "over_seeds": seed_test, "over_rollouts": roll, "verdict": verdict}


def _plural(k: int, word: str) -> str:
    return f"{k} {word}{'' if k == 1 else 's'}"


def paper_methods(paper_rows: dict[str, str] | None = None) -> dict[str, str]:
    """The method that stands for each of the paper's rows: the one ``paper_rows`` names, else the namesake
    (an experiment whose "LIMT" is not the paper's recipe maps the paper's LIMT row to the method that is)."""
    rows = dict(paper_rows or {})
    unknown = sorted(set(rows) - set(PAPER_TABLE))
    if unknown:
        raise KeyError(f"paper_rows: {unknown} are not rows of the paper's table ({', '.join(PAPER_TABLE)})")
    out = {p: rows.get(p, p) for p in PAPER_ORDER}
    if len(set(out.values())) < len(out):
        raise ValueError(f"paper_rows: two of the paper's rows would be read by one method ({out})")
    return out


def paper_orderings(present, paper_rows: dict[str, str] | None = None) -> list[tuple[str, str]]:
    """The paper's ordering over the methods that stand for its rows, restricted to the methods present: each
    adjacent pair, plus LIMT > MT-SAC:raw."""
    rows = paper_methods(paper_rows)
    chain = [rows[p] for p in PAPER_ORDER if rows[p] in set(present)]
    pairs = list(zip(chain, chain[1:]))
    top, raw = rows["LIMT"], rows["MT-SAC:raw"]
    if top in chain and raw in chain and (top, raw) not in pairs:
        pairs.append((top, raw))
    return pairs


def compare(
    methods: dict[str, list[dict]], tasks, which: str | None, paper_rows: dict[str, str] | None = None
) -> dict:
    """Orderings and the LIMT / MT-SAC:raw ratio from each method's finished runs (``{name: [result, ...]}``),
    the paper's rows read by the methods ``paper_rows`` maps them to (default: the namesakes)."""
    rows = paper_methods(paper_rows)
    present = [m for m, runs in methods.items() if runs]
    tests = [
        {"a": a, "b": b, **ordering_test(methods[a], methods[b], tasks, which)}
        for a, b in paper_orderings(present, rows)
    ]
    ratio = None
    top, raw = rows["LIMT"], rows["MT-SAC:raw"]
    if top in present and raw in present:
        la = np.mean([_final(d, which)["multi_task"] for d in methods[top]])
        lb = np.mean([_final(d, which)["multi_task"] for d in methods[raw]])
        ratio = {
            "a": top,
            "b": raw,
            "limt": float(la),
            "mtsac_raw": float(lb),
            "ratio": float(la / lb) if lb > 0 else None,
            "paper": PAPER_TABLE["LIMT"] / PAPER_TABLE["MT-SAC:raw"],
        }
    controls = [
        {"a": a, "b": b, "question": q, **ordering_test(methods[a], methods[b], tasks, which)}
        for a, b, q in CONTROL_QUESTIONS
        if a in present and b in present
    ]
    return {
        "instructions": which,
        "paper_rows": rows,
        "orderings": tests,
        "controls": controls,
        "ratio": ratio,
    }


def _p(p: float | None) -> str:
    return "-" if p is None else ("< 0.001" if p < 1e-3 else f"{p:.3f}")


def _test_row(t: dict) -> str:
    s, r = t["over_seeds"], t["over_rollouts"]
    return (
        f"| {t['a']} > {t['b']} | {s['n']} | {100 * s['diff']:+.1f} | {_p(s['p'])} | "
        f"{r['only_a']} / {r['only_b']} | {_p(r['p'])} | {t['verdict']} |"
    )


def comparison_markdown(comp: dict, table: dict, env: str = "this experiment's env") -> list[str]:
    """The paper's table beside ours (in ``env``), the orderings and the ratio, as markdown lines."""
    which = comp["instructions"] or "final-epoch"
    lines = [
        f"## The paper's table beside ours (multi-task success %, ours on the `{which}` instructions)",
        "",
        f"| method | paper (CALVIN D) | ours ({env}, mean ± std) | seeds |",
        "|---|---|---|---|",
    ]
    # method -> the paper's row it stands for, the paper's worst first
    stands_for = {m: p for p, m in reversed(paper_methods(comp.get("paper_rows")).items())}
    for name in dict.fromkeys([*stands_for, *table]):
        row = table.get(name)
        p = stands_for.get(name)
        if p is None and row is None:
            continue
        paper = "-" if p is None else f"{PAPER_TABLE[p]:.2f}" + ("" if p == name else f" (the paper's {p})")
        ours = (
            "-"
            if row is None
            else f"{100 * row['multi_task']['mean']:.1f} ± {100 * row['multi_task']['std']:.1f}"
        )
        lines.append(f"| {name} | {paper} | {ours} | {0 if row is None else row['multi_task']['n']} |")
    lines += [
        "",
        f"## The paper's orderings (one-sided paired tests, `{which}` instructions, significance {SIGNIFICANCE})",
        "",
        "The verdict reads the test over seeds (it counts training randomness); the test over rollouts matched "
        "by seed, task and start state conditions on the trained networks.",
        "",
        "| ordering | seeds | mean difference (points) | p, over seeds | rollouts A only / B only | "
        "p, over rollouts | verdict |",
        "|---|---|---|---|---|---|---|",
    ]
    lines += [_test_row(t) for t in comp["orderings"]]
    if not comp["orderings"]:
        lines.append("| (no two methods of the paper's ordering have finished runs) | | | | | | |")
    if comp.get("controls"):
        lines += [
            "",
            f"## The controls: why LIMT wins (the same tests, `{which}` instructions)",
            "",
            "| question | ordering | seeds | mean difference (points) | p, over seeds | rollouts A only / B only | "
            "p, over rollouts | verdict |",
            "|---|---|---|---|---|---|---|---|",
        ]
        lines += [f"| {t['question']} {_test_row(t)}" for t in comp["controls"]]
    r = comp.get("ratio")
    if r is not None:
        a, b = r.get("a", "LIMT"), r.get("b", "MT-SAC:raw")
        ours = f"undefined ({b} scores 0)" if r["ratio"] is None else f"{r['ratio']:.1f}x"
        lines += [
            "",
            f"{a} / {b}: **{ours}** ({100 * r['limt']:.1f} / {100 * r['mtsac_raw']:.1f}); the paper's "
            f"LIMT / MT-SAC:raw: {r['paper']:.1f}x.",
        ]
    return lines + [""]

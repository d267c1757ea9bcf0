"""Token following after warm-up: do episodes execute the mode their token stands for?

For every suite (``--suites``) and every warm-up variant (``--variants``):

1. expert demos on the *train* init states (``--demos-per-task`` per task; ``modes``
   as the variant says: one sampled mode per init state, or every feasible mode of each
   init state);
2. tokens: per-task K-means (``--K``), the default encoder;
3. warm-up SFT of the token-conditioned policy as the variant says, and of the
   baseline (``use_token=False``) on the very same samples (shared between variants
   whose samples are the same);
4. on the first ``--eval-init-states`` *eval* init states of every task (disjoint from
   train), greedy actions (per-bin argmax, or the bins' expected value where
   the variant sets ``decoding="mean"``, the RL recipe's deployed action):

   * **following**: :func:`~torchrl_extoken.evaluation.token_following` over the
     fixed-token sweep (every token on every init state; only init states with two or
     more feasible modes count), over all episodes and over successful ones;
   * **success**: the sweep's mean (the expected success of a uniform token), its mean
     over the tokens whose mode is feasible on the layout
     (:func:`~torchrl_extoken.evaluation.feasible_tokens`) and over the blocked ones, the
     oracle best-of-K (an upper bound), the baseline, and the deployed ExToken policy: the
     token of a selector warmed up on the same demos (argmax,
     :func:`~torchrl_extoken.recipes.make_selector`), with a paired 95% interval of its
     per-episode difference to the baseline;
   * **distinctness**: :func:`~torchrl_extoken.evaluation.token_distinctness`
     (between / within-token end-effector path distance, ``--distinct-init-states``).

Variants (``VARIANTS``): ``before`` is the warm-up of ``benchmarks/warmup_eval.py`` before
this benchmark existed; the others change one lever (or a combination) of it.

Writes ``--out/--name.json`` (every number, rewritten after each variant) and
``--out/--name.md`` (the tables). ``--merge`` joins the files of several runs (e.g. one
per suite, run in parallel) into one, with a before / after table.

Usage::

    python benchmarks/token_following.py --suites spatial object --variants before queries
    python benchmarks/token_following.py --name token_following   # all suites, before / after
    python benchmarks/token_following.py --merge screen_spatial screen_object --name token_following
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from torchrl_extoken.analysis import mean_ci
from torchrl_extoken.envs.suite.suites import SUITES, get_suite
from torchrl_extoken.evaluation import (
    SUCCESS_METRIC,
    evaluate,
    evaluate_tokens,
    executed_modes,
    feasible_modes,
    feasible_tokens,
    token_distinctness,
    token_following,
)
from torchrl_extoken.recipes import (
    command_line,
    make_book,
    make_demos,
    make_selector,
    make_warmup,
    source_fingerprint,
    versions,
    write_results,
)
from torchrl_extoken.tokens import StatePathEncoder, cluster_modes

#: the warm-up of benchmarks/warmup_eval.py (2000 steps, batch 64, lr 1e-3, the subset)
BEFORE = {"demo_modes": "sample", "demos_used": "subset", "per_cluster": None, "steps": 2000,
          "early_stopping": None, "net_kwargs": {"token_input": "slot"},
          "resample": "arc_length", "blocked_tokens": "none", "decoding": "argmax",
          "instruction": "hash", "lr": 1e-3, "batch_size": 64, "lr_schedule": "constant"}
VARIANTS = {
    "before": {},
    # the whole pipeline as it was: also the encoder's earlier time resampling
    "before_time": {"resample": "time"},
    "early_stop": {"steps": 6000, "early_stopping": 4},
    "multimode": {"demo_modes": "all"},
    "queries": {"net_kwargs": {"token_input": "queries"}},
    "all_demos": {"demos_used": "all"},
    "subset6": {"per_cluster": 6},
    "multimode_queries": {"demo_modes": "all", "net_kwargs": {"token_input": "queries"}},
    "multimode_all": {"demo_modes": "all", "demos_used": "all"},
    "multimode_all_queries": {"demo_modes": "all", "demos_used": "all",
                              "net_kwargs": {"token_input": "queries"}},
    "multimode_all_queries_es": {"demo_modes": "all", "demos_used": "all",
                                 "net_kwargs": {"token_input": "queries"}, "steps": 6000,
                                 "early_stopping": 4},
    # the deployed greedy action of the RL recipe: the bins' expected value, not their argmax
    "before_mean": {"decoding": "mean"},
    "multimode_all_queries_es_mean": {"demo_modes": "all", "demos_used": "all",
                                      "net_kwargs": {"token_input": "queries"}, "steps": 6000,
                                      "early_stopping": 4, "decoding": "mean"},
    # the RL recipe's warm-up (recipes.prepare_rl): every demo, 3000 steps at lr 3e-4 in
    # batches of 128, task-id instructions, the expected-value action
    "recipe": {"demos_used": "all", "steps": 3000, "decoding": "mean", "instruction": "task_id",
               "lr": 3e-4, "batch_size": 128},
    # the same, twice as long: does more warm-up success raise following where failures
    # hold it down (object, goal)?
    "recipe_6k": {"demos_used": "all", "steps": 6000, "decoding": "mean",
                  "instruction": "task_id", "lr": 3e-4, "batch_size": 128},
    # longer still, and the same steps with the rate decayed to zero (cosine): is the
    # following that failures hold down (object at K=3) a matter of BC converging?
    "recipe_12k": {"demos_used": "all", "steps": 12000, "decoding": "mean",
                   "instruction": "task_id", "lr": 3e-4, "batch_size": 128},
    "recipe_6k_cosine": {"demos_used": "all", "steps": 6000, "decoding": "mean",
                         "instruction": "task_id", "lr": 3e-4, "batch_size": 128,
                         "lr_schedule": "cosine"},
    "recipe_12k_cosine": {"demos_used": "all", "steps": 12000, "decoding": "mean",
                          "instruction": "task_id", "lr": 3e-4, "batch_size": 128,
                          "lr_schedule": "cosine"},
    # every token whose mode no demo shows from a state also trained on that state's demos
    "multimode_all_queries_es_fallback": {"demo_modes": "all", "demos_used": "all",
                                          "net_kwargs": {"token_input": "queries"},
                                          "steps": 6000, "early_stopping": 4,
                                          "blocked_tokens": "fallback"},
    # FiLM: the token scales and shifts the trunk's features after every layer
    "film_es": {"net_kwargs": {"token_input": "film"}, "steps": 6000, "early_stopping": 4},
    "multimode_all_film_es": {"demo_modes": "all", "demos_used": "all",
                              "net_kwargs": {"token_input": "film"}, "steps": 6000,
                              "early_stopping": 4},
}


def variant_config(name: str) -> dict:
    """The full warm-up settings of a variant."""
    if name not in VARIANTS:
        raise ValueError(f"Unknown variant {name!r}; expected one of {sorted(VARIANTS)}.")
    return {**BEFORE, **VARIANTS[name]}


def mode_breakdown(wins, baseline, book, demos, token_feasible) -> dict:
    """Where the token policy and the baseline win: success per mode, by layout kind.

    On layouts with one feasible mode there is nothing to choose, so a gap there is skill;
    on multi-mode layouts the token policy's success per token mode (feasible tokens
    only) sits next to the baseline's per *executed* mode (nearest centroid's majority
    mode, :func:`~torchrl_extoken.evaluation.executed_modes`), with how often the
    baseline chose each mode.

    ``wins`` is the fixed-token sweep's success, bool ``[tasks, init, K]``; ``token_feasible`` is :func:`~torchrl_extoken.evaluation.feasible_tokens` on the
    sweep's init states.

    Returns:
        ``{"single_mode": {"token", "baseline", "n_states"}, "multi_mode": {"token",
        "baseline", "n_states", "per_mode": {mode: {"token_success", "token_episodes",
        "baseline_share", "baseline_success"}}}}``.
    """
    meaning = cluster_modes(book, demos)
    families = get_suite(baseline.suite).tasks
    feasible = feasible_modes(baseline.suite, baseline.task_ids, baseline.split,
                              baseline.n_init_states)
    executed = executed_modes(baseline, book, demos)
    acc = {kind: {"token": [], "baseline": [], "n_states": 0} for kind in ("single", "multi")}
    per_mode: dict = {}
    for row, t in enumerate(baseline.task_ids):
        modes = meaning[t]
        for i in range(baseline.n_init_states):
            ok = token_feasible[row, i]
            kind = "multi" if int(feasible[row][i].sum()) >= 2 else "single"
            acc[kind]["n_states"] += 1
            acc[kind]["token"] += wins[row, i][ok].float().tolist()
            acc[kind]["baseline"].append(float(baseline.success[row, i]))
            if kind == "single":
                continue
            for k in torch.nonzero(ok).flatten().tolist():
                cell = per_mode.setdefault(families[t].modes[modes[k]], {"tok": [], "base": []})
                cell["tok"].append(float(wins[row, i, k]))
            mode = int(executed[row, i])
            name = families[t].modes[mode] if mode >= 0 else "none"
            per_mode.setdefault(name, {"tok": [], "base": []})["base"].append(
                float(baseline.success[row, i]))

    def mean(v):
        return float(np.mean(v)) if v else None

    n_multi = max(acc["multi"]["n_states"], 1)
    return {
        f"{kind}_mode": {"token": mean(a["token"]), "baseline": mean(a["baseline"]),
                         "n_states": a["n_states"]} for kind, a in acc.items()
    } | {"per_mode": {m: {"token_success": mean(c["tok"]), "token_episodes": len(c["tok"]),
                          "baseline_share": len(c["base"]) / n_multi,
                          "baseline_success": mean(c["base"])}
                      for m, c in sorted(per_mode.items())}}


def run_suite(suite: str, args, bar: tqdm, out: dict, save) -> dict:
    """Every variant of one suite (demos, books and baselines shared where equal).

    ``out`` is filled variant by variant, and ``save()`` is called after each.
    """
    seed, K = args.seed, args.K
    demos, books, baselines, selectors = {}, {}, {}, {}
    ev = dict(tasks=args.tasks, n_init_states=args.eval_init_states, seed=seed, progress=False)
    for name in args.variants:
        cfg = variant_config(name)
        if args.sft_steps is not None:
            cfg["steps"] = args.sft_steps
        t0 = time.perf_counter()
        bar.set_postfix_str(f"{suite}/{name}: demos")
        if cfg["demo_modes"] not in demos:
            demos[cfg["demo_modes"]] = make_demos(suite, args.demos_per_task, seed=seed,
                                                  modes=cfg["demo_modes"], tasks=args.tasks,
                                                  progress=False)
        book_key = (cfg["demo_modes"], cfg["resample"])
        if book_key not in books:
            books[book_key] = make_book(demos[cfg["demo_modes"]], K, seed=seed,
                                        encoder=StatePathEncoder(resample=cfg["resample"]))
        ds, book = demos[cfg["demo_modes"]], books[book_key]
        data_key = (cfg["demo_modes"], cfg["resample"], cfg["demos_used"], cfg["per_cluster"],
                    cfg["steps"], cfg["early_stopping"], cfg["blocked_tokens"], cfg["decoding"],
                    cfg["instruction"], cfg["lr"], cfg["batch_size"], cfg["lr_schedule"])
        need_baseline = data_key not in baselines
        bar.set_postfix_str(f"{suite}/{name}: SFT")
        run = make_warmup(ds, book, chunk_size=8, per_cluster=cfg["per_cluster"],
                          steps=cfg["steps"], batch_size=cfg["batch_size"], lr=cfg["lr"],
                          lr_schedule=cfg["lr_schedule"],
                          seed=seed, instruction=cfg["instruction"],
                          demos_used=cfg["demos_used"], early_stopping=cfg["early_stopping"],
                          val_every=200, net_kwargs=cfg["net_kwargs"],
                          blocked_tokens=cfg["blocked_tokens"], decoding=cfg["decoding"],
                          baseline=need_baseline, progress=False)
        tok = run.policies["extoken"]
        bar.set_postfix_str(f"{suite}/{name}: eval")
        sweep = evaluate_tokens(tok, suite, K, record_paths=True, **ev)
        if need_baseline:
            baselines[data_key] = evaluate(run.policies["baseline"], suite, tokens=None,
                                           record_paths=True, **ev)
        base = baselines[data_key]
        if book_key not in selectors:
            # the selector reads the initial observation, never the policy: one per book
            selectors[book_key] = make_selector(ds, book, steps=args.selector_steps, seed=seed)
        selector, selector_warmup = selectors[book_key]
        picked = evaluate(tok, suite, tokens=selector, **ev)
        ok = feasible_tokens(book, ds, suite, sweep.task_ids,
                             n_init_states=args.eval_init_states)[..., :K]
        wins = sweep.success.permute(1, 2, 0)  # [tasks, init, K]
        gap = mean_ci((picked.success.float() - base.success.float()).flatten())
        follow = token_following(sweep, book, ds)
        follow_all = token_following(sweep, book, ds, tokens="all")
        follow_ok = token_following(sweep, book, ds, episodes="success")
        bar.set_postfix_str(f"{suite}/{name}: distinctness")
        dist = token_distinctness(tok, suite, K, tasks=args.tasks, split="eval",
                                  n_init_states=args.distinct_init_states, seed=seed,
                                  progress=False)
        res = run.results["extoken"]
        out[name] = {
            "config": cfg,
            "following": follow.following,
            "following_successful": follow_ok.following,
            "following_all_tokens": follow_all.following,
            # the best any policy can score counting every token: blocked modes can't be followed
            "all_tokens_ceiling": follow.n_counted / max(follow_all.n_counted, 1),
            "following_detail": follow.to_dict(),
            "following_all_detail": follow_all.to_dict(),
            "success_uniform": float(sweep.success.float().mean()),
            "success_oracle": sweep.oracle().mean,
            "success_feasible": float(wins[ok].float().mean()) if ok.any() else None,
            "success_blocked": float(wins[~ok].float().mean()) if (~ok).any() else None,
            "uniform_pick_feasible": float(ok.float().mean()),
            "success_selector": picked.mean,
            "selector_pick_feasible": float(ok.gather(-1, picked.tokens.unsqueeze(-1)).float().mean()),
            # greedy actions on fixed init states: the pick's episode replays its sweep cell
            "selector_matches_sweep": float((wins.gather(-1, picked.tokens.unsqueeze(-1))
                                             .squeeze(-1) == picked.success).float().mean()),
            "selector_minus_baseline": {"mean": gap.mean, "lo": gap.lo, "hi": gap.hi,
                                        "n_episodes": gap.n},
            "selector_warmup": {"held_out_accuracy": selector_warmup.held_out_accuracy,
                                "chance": selector_warmup.chance},
            "success_baseline": base.mean,
            "mode_breakdown": mode_breakdown(wins, base, book, ds, ok),
            "success_per_token": sweep.to_dict()["success_per_token"],
            "distinctness": dist.ratio,
            "distinctness_detail": dist.to_dict(),
            "sft": {"steps_done": res.steps, "best_step": res.best_step,
                    "stopped_early": res.stopped_early, "val_history": res.val_history,
                    "final_loss_bc": float(np.mean([h["loss_bc"] for h in res.history[-3:]])),
                    "n_samples": int(run.data.batch_size[0])},
            "demos": {"modes": cfg["demo_modes"], "n": len(ds),
                      "expert_success": float(ds.td["success"].float().mean())},
            "seconds": round(time.perf_counter() - t0, 1),
        }
        bar.update()
        tqdm.write(f"{suite}/{name}: following {follow.following:.3f} (all tokens "
                   f"{follow_all.following:.3f}; successful "
                   f"{follow_ok.following:.3f}), success uniform {out[name]['success_uniform']:.3f}, "
                   f"selector {picked.mean:.3f} vs baseline {base.mean:.3f}, "
                   f"distinctness {dist.ratio:.2f}, "
                   f"{out[name]['seconds']} s")
        save()
    return out


def _fmt(v, digits: int = 3) -> str:
    """A number, or ``n/a`` (runs recorded before a column existed, or nothing to count)."""
    return "n/a" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.{digits}f}"


def _gap(r: dict) -> str:
    g = r.get("selector_minus_baseline")
    return "n/a" if g is None else f"{g['mean']:+.3f} [{g['lo']:+.3f}, {g['hi']:+.3f}]"


#: the numeric columns the mean rows average (``None`` where a run predates a column)
MEAN_KEYS = ("following", "following_successful", "following_all_tokens", "all_tokens_ceiling",
             "success_uniform", "success_feasible", "success_blocked", "success_selector",
             "success_oracle", "success_baseline", "distinctness")


def format_table(payload: dict) -> str:
    """Markdown: one row per (suite, variant)."""
    c = payload["config"]
    lines = [
        f"Token following after warm-up: on {c['eval_init_states']} eval init states per task "
        f"(disjoint from train), every token (K={c['K']}) with greedy actions (argmax, or the mean where a "
        "variant sets decoding=mean); following counts "
        "init states with >= 2 feasible modes and tokens whose mode is feasible there "
        "(executed mode: nearest centroid's majority mode); `all tokens` also counts tokens "
        "to a blocked mode, which no policy can follow (`ceiling`: the best score possible "
        "that way). "
        f"Success metric: {payload['metric']}; `uniform` is the mean over tokens, `feasible "
        "[blocked]` its mean over the tokens whose mode the layout allows [blocks], "
        "`selector` the token of a selector warmed up on the same demos (argmax: the "
        "deployed ExToken policy), `baseline` the use_token=False policy on the same samples; "
        "`selector - baseline` is the paired per-episode difference with its 95% t interval. "
        f"Distinctness: between / within-token EE-path "
        f"distance on {c['distinct_init_states']} eval init states. Seed {c['seed']}, one "
        "run per cell: read differences below ~0.05 as noise. `following (successful eps)` "
        "counts few episodes where success is low (counts in the JSON). `n/a`: a run "
        "recorded before the column existed.",
        "",
        "| suite | variant | following | following (successful eps) | following (all tokens) "
        "[ceiling] | success uniform | success feasible [blocked] | success selector | "
        "success baseline | selector - baseline [95% CI] | success oracle | distinctness | "
        "SFT steps (best) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for suite, by_var in payload["suites"].items():
        for name, r in by_var.items():
            best = r["sft"]["best_step"]
            steps = f"{r['sft']['steps_done']}" + (f" ({best})" if best is not None else "")
            lines.append(
                f"| {suite} | {name} | {r['following']:.3f} | {r['following_successful']:.3f} | "
                f"{r['following_all_tokens']:.3f} [{r['all_tokens_ceiling']:.2f}] | "
                f"{r['success_uniform']:.3f} | {_fmt(r.get('success_feasible'))} "
                f"[{_fmt(r.get('success_blocked'))}] | {_fmt(r.get('success_selector'))} | "
                f"{r['success_baseline']:.3f} | {_gap(r)} | {r['success_oracle']:.3f} | "
                f"{r['distinctness']:.2f} | {steps} |")
    names = payload["config"]["variants"]
    if len(payload["suites"]) > 1:
        for name in names:
            suites = [s for s, by_var in payload["suites"].items() if name in by_var]
            if len(suites) < 2:
                continue
            rows = [payload["suites"][s][name] for s in suites]
            m = {k: np.nanmean([np.nan if r.get(k) is None else r[k] for r in rows])
                 for k in MEAN_KEYS}
            lines.append(
                f"| **mean ({', '.join(suites)})** | **{name}** | **{m['following']:.3f}** | "
                f"{_fmt(m['following_successful'])} | {m['following_all_tokens']:.3f} "
                f"[{m['all_tokens_ceiling']:.2f}] | {m['success_uniform']:.3f} | "
                f"{_fmt(m['success_feasible'])} [{_fmt(m['success_blocked'])}] | "
                f"{_fmt(m['success_selector'])} | {m['success_baseline']:.3f} | | "
                f"{m['success_oracle']:.3f} | {m['distinctness']:.2f} | |")
    lines += format_breakdown(payload)
    lines += ["", "Variants: " + "; ".join(f"`{n}` = {VARIANTS[n] or 'the warm-up before'}"
                                           for n in names) + ".",
              "", f"Command: `{payload['command']}`; "
              + ("summed wall time of the merged runs " if "merged_from" in payload
                 else "wall time ") + f"{payload['seconds']:.0f} s.", ""]
    return "\n".join(lines)


def format_breakdown(payload: dict) -> list[str]:
    """Markdown lines: :func:`mode_breakdown` of the rows that have one."""
    rows = [(suite, name, r["mode_breakdown"]) for suite, by_var in payload["suites"].items()
            for name, r in by_var.items() if "mode_breakdown" in r]
    if not rows:
        return []
    lines = ["", "Where success is won or lost (`mode_breakdown`): on layouts with one feasible "
             "mode the token policy (feasible tokens) against the baseline is skill alone; on "
             "multi-mode layouts, per mode, the token policy's success with that mode's tokens "
             "against how often the baseline executed that mode, and its success when it did. "
             "A failed episode's executed mode is only its nearest cluster's, so the "
             "baseline's per-mode success leans on which modes its failures resemble: compare "
             "the layout-kind columns, and read the per-mode ones for the baseline's choices.",
             "", "| suite | variant | one-mode layouts: token / baseline (states) | multi-mode "
             "layouts: token / baseline (states) | per mode: token success (episodes); "
             "baseline share, success |", "|---|---|---|---|---|"]
    for suite, name, mb in rows:
        one, multi = mb["single_mode"], mb["multi_mode"]
        modes = "; ".join(f"{m}: {_fmt(c['token_success'], 2)} ({c['token_episodes']}); "
                          f"{c['baseline_share']:.2f}, {_fmt(c['baseline_success'], 2)}"
                          for m, c in mb["per_mode"].items())
        lines.append(f"| {suite} | {name} | {_fmt(one['token'])} / {_fmt(one['baseline'])} "
                     f"({one['n_states']}) | {_fmt(multi['token'])} / "
                     f"{_fmt(multi['baseline'])} ({multi['n_states']}) | {modes} |")
    return lines


def merge(out: Path, names: list[str], name: str, before: str, after: str) -> dict:
    """Joins the per-suite result files ``out/<names>.json`` into ``out/<name>.json|md``.

    Adds a before / after table: variant ``before`` against variant ``after`` per suite.
    """
    import json

    parts = [json.loads((out / f"{n}.json").read_text()) for n in names]
    payload = {**parts[0], "benchmark": "token_following", "command": command_line(),
               "merged_from": [f"{n}.json" for n in names], "suites": {}, "variants": {},
               "part_commands": [p["command"] for p in parts],
               "seconds": sum(p.get("seconds", 0.0) for p in parts)}
    variants = []
    for p in parts:
        for suite, by_var in p["suites"].items():
            payload["suites"].setdefault(suite, {}).update(by_var)
        payload["variants"].update(p["variants"])
        variants += [v for v in p["config"]["variants"] if v not in variants]
    payload["config"] = {**parts[0]["config"], "variants": variants,
                         "suites": list(payload["suites"])}
    if before == after:
        # one variant merged across runs: nothing to compare
        write_results(out, name, payload, table=format_table(payload))
        return payload
    payload["before_after"] = {"before": before, "after": after, "suites": {}}
    for suite, by_var in payload["suites"].items():
        if before in by_var and after in by_var:
            b, a = by_var[before], by_var[after]
            payload["before_after"]["suites"][suite] = {
                k: {"before": b.get(k), "after": a.get(k)} for k in BEFORE_AFTER_KEYS}
    table = format_table(payload) + format_before_after(payload)
    write_results(out, name, payload, table=table)
    return payload


#: the columns of the before / after table
BEFORE_AFTER_KEYS = ("following", "following_successful", "following_all_tokens",
                     "success_uniform", "success_feasible", "success_selector",
                     "success_baseline", "success_oracle", "distinctness")


def format_before_after(payload: dict) -> str:
    """Markdown: the before / after rows per suite."""
    ba = payload["before_after"]
    lines = ["", f"### Before (`{ba['before']}`) / after (`{ba['after']}`)", "",
             "| suite | following | following (successful) | following (all tokens) | "
             "success uniform | success feasible tokens | success selector | "
             "success baseline (same samples) | success oracle | distinctness |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for suite, r in ba["suites"].items():
        cells = " | ".join(f"{_fmt(r[k]['before'])} -> {_fmt(r[k]['after'])}"
                           for k in BEFORE_AFTER_KEYS)
        lines.append(f"| {suite} | {cells} |")
    return "\n".join(lines + [""])


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--suites", nargs="+", default=list(SUITES), choices=SUITES)
    p.add_argument("--variants", nargs="+", default=["before", "recipe_6k"],
                   choices=list(VARIANTS))
    p.add_argument("--tasks", type=int, nargs="+", default=None,
                   help="suite-local task ids (default: every task of the suite)")
    p.add_argument("--sft-steps", type=int, default=None,
                   help="override every variant's SFT steps (quick screens and tests)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--demos-per-task", type=int, default=50)
    p.add_argument("--K", type=int, default=6)
    p.add_argument("--eval-init-states", type=int, default=10)
    p.add_argument("--distinct-init-states", type=int, default=2)
    p.add_argument("--selector-steps", type=int, default=300,
                   help="cross-entropy warm-up steps of the selector (the recipe's)")
    p.add_argument("--out", default="results/token_following")
    p.add_argument("--name", default="token_following")
    p.add_argument("--merge", nargs="+", default=None, metavar="NAME",
                   help="join the result files out/NAME.json of earlier runs into out/--name "
                        "instead of running (with a before / after table)")
    p.add_argument("--before", default="before", help="the before variant of --merge")
    p.add_argument("--after", default="recipe_6k",
                   help="the after variant of --merge (equal to --before: no before / after table)")
    args = p.parse_args(argv)
    if args.merge:
        merged = merge(Path(args.out), args.merge, args.name, args.before, args.after)
        print(format_before_after(merged) if "before_after" in merged else
              format_table(merged))
        return merged
    torch.set_num_threads(1)
    payload = {
        "benchmark": "token_following",
        "command": command_line(),
        "metric": SUCCESS_METRIC,
        "config": {k: v for k, v in vars(args).items() if k not in ("out", "name")},
        "variants": {n: variant_config(n) for n in args.variants},
        "versions": versions(),
        "source_sha1": source_fingerprint(),
        "suites": {},
    }
    t0 = time.perf_counter()
    bar = tqdm(total=len(args.suites) * len(args.variants), desc="token_following", unit="run")
    def save():
        # after every variant: an interrupted run keeps what it measured
        payload["seconds"] = time.perf_counter() - t0
        write_results(args.out, args.name, payload, table=format_table(payload))

    for suite in args.suites:
        run_suite(suite, args, bar, payload["suites"].setdefault(suite, {}), save)
    bar.close()
    payload["seconds"] = time.perf_counter() - t0
    table = format_table(payload)
    write_results(args.out, args.name, payload, table=table)
    print(table)
    return payload


if __name__ == "__main__":
    main()

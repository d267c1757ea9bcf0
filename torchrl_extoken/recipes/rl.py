"""RL recipes: the token selector's warm-up and one GRPO run per trainer mode.

The three modes of :data:`~torchrl_extoken.recipes.presets.MODES` share one code path,
:func:`~torchrl_extoken.training.train_grpo`; they differ only in the policy they start
from and in where each group's token comes from:

* ``grpo``: the ``use_token=False`` baseline of the warm-up, no token;
* ``uniform``: the token-conditioned warm-up policy, a uniform token per group;
* ``extoken``: the same policy, the :class:`~torchrl_extoken.modules.TokenSelector`'s
  token per group (warmed up on the demos' clusters, then REINFORCE), argmax at eval.

:func:`run_mode` trains *copies*, so one warm-up serves every mode and seed.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import torch

from ..arguments import check_arguments, choice, count, flag, number, optional, task_list
from ..envs.dataset import DemoDataset
from ..envs.spec import GRPOEnvSpec, env_sizes, env_spec
from ..modules import TokenSelector
from ..tokens import TokenBook
from ..training import GRPOConfig, GRPOResult, train_grpo
from ..training.device import resolve_device
from ..training.run_inputs import tensordict_digest
from ..training.selector_warmup import SelectorWarmupResult, warmup_selector
from ..utils import atomic_write_json, read_json_file
from ..validation import check_int, check_one_of
from .factories import WarmupRun, demo_num_tasks, demo_sizes, make_book, make_demos, make_warmup
from .presets import (
    FEW_SHOT_START,
    MODES,
    RECIPE_K,
    RECIPE_START,
    RECIPE_WARMUP_STEPS,
    run_config,
)

__all__ = ["make_selector", "run_mode", "mode_policy", "prepare_rl", "RLStart", "start_path",
           "benchmark_start"]

def benchmark_start(settings: dict, seed: int, cache, *, progress=True,
                    token_policy: bool = True) -> RLStart:
    """The RL start a benchmark cell of warm-up ``seed`` begins from.

    Where ``settings`` are the recipe's (:data:`RECIPE_START`), the shared cache of
    :func:`start_path`, so every benchmark starts from the same warm-up; else ``cache``,
    the benchmark's own folder.

    Args:
        settings (dict): the scale's settings: ``suite``, ``tasks``, ``demos_per_task``,
            ``warmup_steps`` and optionally ``K``.
        seed (int): the warm-up seed.
        cache (path): where a non-recipe start is cached.

    Keyword Args:
        progress (bool or str): see :func:`prepare_rl`.
        token_policy (bool): also warm up the token-conditioned policy. Defaults to
            ``True``; a benchmark of mode ``grpo`` alone can skip it.

    Example:
        >>> start = benchmark_start(SCALES["medium"], 0, out / "shared")  # doctest: +SKIP
    """
    subset = settings.get("demos_used", "all") == "subset"
    preset = FEW_SHOT_START if subset else RECIPE_START
    shared = all(settings.get(k, "all" if k == "demos_used" else None) == v
                 for k, v in preset.items())
    path = start_path(settings["suite"], seed, "fewshot" if subset else "recipe") if shared \
        else cache
    return prepare_rl(settings["suite"], tasks=settings["tasks"],
                      demos_per_task=settings["demos_per_task"], K=settings.get("K", RECIPE_K),
                      warmup_steps=settings["warmup_steps"], seed=seed, path=path,
                      progress=progress, demos_used=settings.get("demos_used", "all"),
                      per_cluster=settings.get("per_cluster"), token_policy=token_policy)


def start_path(suite: str, seed: int = 0, preset: str = "recipe", root="results") -> Path:
    """Where the benchmarks cache an RL start of ``suite`` for warm-up ``seed``.

    Every benchmark that starts from the recipe's default :func:`prepare_rl` (all tasks,
    50 demos per task, :data:`RECIPE_K`, :data:`RECIPE_WARMUP_STEPS`) shares this cache,
    so a warm-up (~15 min per policy on one core) is trained once per seed; the few-shot
    start (:data:`FEW_SHOT_START`) has its own.

    Args:
        suite (str): the embedded suite.
        seed (int): the warm-up seed (demos, tokens, SFT, selector). Defaults to ``0``.
        preset (str): ``"recipe"`` (default) or ``"fewshot"``.
        root (path): the results folder. Defaults to ``"results"``.

    Example:
        >>> start_path("spatial").as_posix(), start_path("spatial", 2).as_posix()
        ('results/rl_start/spatial', 'results/rl_start/spatial_seed2')
        >>> start_path("spatial", 0, "fewshot").as_posix()
        'results/rl_start/spatial_fewshot'
    """
    check_one_of("preset", preset, ("recipe", "fewshot"))
    name = suite if preset == "recipe" else f"{suite}_fewshot"
    name = name if int(seed) == 0 else f"{name}_seed{int(seed)}"
    return Path(root) / "rl_start" / name


def make_selector(
    demos,
    book,
    *,
    instruction: str = "task_id",
    steps: int = 300,
    lr: float = 3e-3,
    held_out: float = 0.25,
    seed: int = 0,
    label_smoothing: float = 0.0,
    **net_kwargs,
) -> tuple[TokenSelector, SelectorWarmupResult]:
    """Builds a :class:`~torchrl_extoken.modules.TokenSelector` and warms it up on the demos.

    The warm-up is cross-entropy from each demo's initial observation to its cluster's
    token (:func:`~torchrl_extoken.training.warmup_selector`), so that RL starts from
    the behaviour mode the demos show for that layout.

    Args:
        demos (DemoDataset): the demos the book was fitted on.
        book (TokenBook): their tokens (``K`` is read from it).

    Keyword Args:
        instruction (str): the selector's instruction input, ``"task_id"`` (default; what
            the recipe's policies read) or ``"hash"``.
        steps (int): warm-up steps. Defaults to ``300``.
        lr (float): warm-up learning rate. Defaults to ``3e-3``.
        held_out (float): fraction of each task's demos held out to measure accuracy.
            Defaults to ``0.25``.
        seed (int): seeds the selector's weights and the warm-up. Defaults to ``0``.
        label_smoothing (float): see :func:`~torchrl_extoken.training.warmup_selector`.
            Defaults to ``0.0``.
        **net_kwargs: forwarded to :class:`~torchrl_extoken.modules.TokenSelectorNet`.

    Returns:
        ``(selector, warmup_result)``.

    Example:
        >>> from torchrl_extoken.recipes import make_book, make_demos
        >>> demos = make_demos("spatial", 6, tasks=[0], progress=False)
        >>> selector, result = make_selector(demos, make_book(demos, K=2), steps=5)
        >>> selector.num_tokens, 0.0 <= result.train_accuracy <= 1.0
        (2, True)
    """
    num_tasks = demo_num_tasks(demos) if instruction == "task_id" else None
    net_kwargs = {"state_dim": demo_sizes(demos)["state_dim"], **net_kwargs}
    mask = book.token_mask()
    if instruction == "task_id" and not bool(mask[list(book.tasks)].all()):
        # per-task K (a book fitted with K="auto"): a task's missing tokens get logit -inf
        full = torch.zeros(num_tasks, book.K, dtype=torch.bool)
        full[: mask.shape[0]] = mask
        net_kwargs.setdefault("token_mask", full)
    selector = TokenSelector(num_tokens=book.K, instruction=instruction, num_tasks=num_tasks,
                             seed=seed, **net_kwargs)
    result = warmup_selector(selector, demos, book, steps=steps, lr=lr, seed=seed,
                             held_out=held_out, label_smoothing=label_smoothing)
    return selector, result


def mode_policy(mode: str, warmup: WarmupRun):
    """A fresh copy of the warm-up policy that ``mode`` starts RL from.

    Args:
        mode (str): ``"grpo"``, ``"uniform"``, ``"extoken"`` or ``"selector_only"``.
        warmup (WarmupRun): what :func:`~torchrl_extoken.recipes.make_warmup` built.

    Returns:
        an :class:`~torchrl_extoken.modules.ExTokenActor`, a deep copy.

    Example:
        >>> mode_policy("grpo", run)  # doctest: +SKIP
    """
    check_one_of("mode", mode, tuple(MODES))
    name = "baseline" if mode == "grpo" else "extoken"
    if name not in warmup.policies:
        raise ValueError(f"mode {mode!r} starts from the {name!r} warm-up policy, but the "
                         f"warm-up trained only {sorted(warmup.policies)}.")
    return copy.deepcopy(warmup.policies[name])


def run_mode(
    mode: str,
    warmup: WarmupRun,
    config: GRPOConfig,
    *,
    selector: TokenSelector | None = None,
) -> tuple[GRPOResult, object, TokenSelector | None]:
    """One GRPO run in ``mode``, from copies of the warm-up policy (and selector).

    Args:
        mode (str): ``"grpo"``, ``"uniform"``, ``"extoken"`` or ``"selector_only"``
            (sets ``config.tokens`` and ``config.update_policy``, :data:`MODE_SETTINGS`).
        warmup (WarmupRun): the warm-up policies.
        config (GRPOConfig): the run; the mode's fields override it.

    Keyword Args:
        selector (TokenSelector, optional): the warmed-up selector, required by
            ``"extoken"`` and ``"selector_only"`` (copied: the given one is left untouched).

    Returns:
        ``(result, trained_policy, trained_selector_or_None)``.

    Example:
        >>> result, policy, selector = run_mode("extoken", run, config,
        ...                                     selector=sel)  # doctest: +SKIP
    """
    actor = mode_policy(mode, warmup)
    config = run_config(mode, base=config)
    if config.mean_offset:
        actor = actor.with_mean_offset()  # zero at first: the same actions
    if config.noise_std_bounds is not None:
        # the learned rollout std starts at the fixed one: the first step's ratio stays 1
        actor = actor.with_learned_noise(config.noise_std, tuple(config.noise_std_bounds))
    trained_selector = None
    if MODES[mode] == "selector":
        if selector is None:
            raise ValueError(f"mode {mode!r} needs the warmed-up selector (selector=), see "
                             "make_selector().")
        trained_selector = copy.deepcopy(selector)
    result = train_grpo(config, actor, selector=trained_selector)
    return result, actor, trained_selector


@dataclasses.dataclass
class RLStart:
    """Everything every RL mode starts from: demos, tokens, warm-up policies, selector.

    Attributes:
        demos (DemoDataset): the expert demos (train init states).
        book (TokenBook): their tokens.
        warmup (WarmupRun): the token-conditioned policy and the baseline.
        selector (TokenSelector): the warmed-up token selector.
        selector_warmup (SelectorWarmupResult): its accuracies.

    Example:
        >>> start = prepare_rl("spatial", tasks=[0], demos_per_task=4, warmup_steps=2,
        ...                    selector_warmup_steps=2, K=2, progress=False)  # doctest: +SKIP
    """

    demos: object
    book: object
    warmup: WarmupRun
    selector: TokenSelector
    selector_warmup: SelectorWarmupResult


#: the file in a prepare_rl cache folder that records the settings its demos and book came from
CACHE_RECORD = "prepare_rl.json"
#: each setting the record holds, and the JSON types its value may have
_CACHE_FIELDS = {"suite": (str,), "tasks": (list, type(None)), "demos_per_task": (int,),
                 "seed": (int,), "demo_modes": (str,), "blocked_tokens": (str,),
                 "given_demos": (dict,)}
#: the settings every record holds (the others came later: a record without them is older)
_CACHE_REQUIRED = ("suite", "demos_per_task", "seed")


def _read_cache_record(record: Path) -> dict:
    """The settings in a cache's record, refused with the file named if it is not one."""
    cached = read_json_file(record, "prepare_rl cache record")
    unknown = sorted(set(cached) - set(_CACHE_FIELDS))
    missing = [k for k in _CACHE_REQUIRED if k not in cached]
    if unknown or missing:
        found = ([f"unknown keys {unknown}"] if unknown else []) + \
            ([f"no {missing}"] if missing else [])
        raise ValueError(
            f"{str(record)!r} is not a prepare_rl cache record of this version's layout "
            f"({'; '.join(found)}; it writes {list(_CACHE_FIELDS)}): delete the cache folder "
            "to rebuild it, or use another path.")
    for key, kinds in _CACHE_FIELDS.items():
        value = cached.get(key)
        if key in cached and (not isinstance(value, kinds) or isinstance(value, bool)):
            raise ValueError(
                f"{str(record)!r} holds {key}={value!r}, which is not a "
                f"{' or '.join('null' if k is type(None) else k.__name__ for k in kinds)}: "
                "not a record this version wrote. Delete the cache folder to rebuild it, or "
                "use another path.")
    return cached


def _check_cache(path: Path, settings: dict) -> None:
    """Refuses a cache made with other demo settings; records them in a new one."""
    record = path / CACHE_RECORD
    if not record.exists():
        path.mkdir(parents=True, exist_ok=True)
        atomic_write_json(record, settings)
        return
    cached = _read_cache_record(record)
    diff = {k: (cached.get(k), v) for k, v in settings.items() if cached.get(k, v) != v}
    if diff:
        raise ValueError(
            f"The cache folder {str(path)!r} was made with other settings "
            f"({', '.join(f'{k}: {a!r} (cache) vs {b!r}' for k, (a, b) in diff.items())}); "
            "use another path, or delete it to rebuild."
        )


#: the rules of :func:`prepare_rl`'s arguments (``K``: an integer >= 1 or "auto")
PREPARE_RL_ARGUMENTS = {
    "demos_per_task": count(1), "warmup_steps": count(0), "selector_warmup_steps": count(0),
    "seed": count(None), "baseline": flag(), "token_policy": flag(),
    "progress": choice(True, False, "lines"), "demo_modes": choice("sample", "all"),
    "blocked_tokens": choice("none", "fallback"), "demos_used": choice("all", "subset"),
    "per_cluster": optional(count(1)), "selector_label_smoothing": number(0, 1, high_open=True),
    "tasks": optional(task_list()),
}


def check_demos_fit(demos, spec: GRPOEnvSpec) -> None:
    """Raises unless ``demos`` are a :class:`~torchrl_extoken.envs.DemoDataset` whose state
    and action widths and task ids fit ``spec``'s env (one env is built to read them).

    Example:
        >>> check_demos_fit(make_demos("spatial", 1, tasks=[0], progress=False),
        ...                 env_spec("spatial"))
    """
    if not isinstance(demos, DemoDataset):
        raise TypeError(f"demos must be a DemoDataset (make_demos, collect_demos or "
                        f"demos_from_trajectories), got {type(demos).__name__}.")
    state_dim, action_dim = env_sizes(spec)
    sizes = demo_sizes(demos)
    if (sizes["state_dim"], sizes["action_dim"]) != (state_dim, action_dim):
        raise ValueError(
            f"The demos have state_dim={sizes['state_dim']} and action_dim="
            f"{sizes['action_dim']}, but {spec.label}'s env has state_dim={state_dim} and "
            f"action_dim={action_dim}: give demos recorded in this env.")
    tasks = demos.td["task_id"]
    if int(tasks.max()) >= spec.num_tasks:
        raise ValueError(f"The demos hold task id {int(tasks.max())}, but {spec.label} has "
                         f"{spec.num_tasks} tasks (ids 0..{spec.num_tasks - 1}).")


def prepare_rl(
    suite: str | GRPOEnvSpec,
    *,
    demos=None,
    tasks=None,
    demos_per_task: int = 50,
    K: int = RECIPE_K,
    warmup_steps: int = RECIPE_WARMUP_STEPS,
    selector_warmup_steps: int = 300,
    seed: int = 0,
    baseline: bool = True,
    token_policy: bool = True,
    path=None,
    progress: bool = True,
    demo_modes: str = "sample",
    blocked_tokens: str = "none",
    selector_label_smoothing: float = 0.0,
    demos_used: str = "all",
    per_cluster: int | None = None,
    device: str = "cpu",
) -> RLStart:
    """Demos, tokens, warm-up (both policies) and the selector, cached under ``path``.

    The recipe's starting point for :func:`run_mode`: a base SFT on every demo with its
    cluster's token (``demos_used="all"``, expected-value decoding, task-id
    instructions) and the ``use_token=False`` baseline on the same samples. With
    ``path``, demos, the book and the SFT checkpoints are reused by later calls, so
    benchmark cells share one warm-up.

    Args:
        suite (str or GRPOEnvSpec): the embedded suite, or the spec of any env that meets
            the GRPO env contract (then ``demos`` is required: the embedded experts act in
            the embedded suite only).

    Keyword Args:
        demos (DemoDataset, optional): the demos to start from, e.g. the user's own
            (:func:`~torchrl_extoken.envs.demos_from_trajectories`) or a scripted policy's
            (:func:`~torchrl_extoken.envs.collect_demos`); default: the embedded experts'
            (``demos_per_task``, ``demo_modes``). With ``path``, the cache records their
            size and seed, not their content.
        tasks (list of int, optional): task ids (default: every task of the suite).
        demos_per_task (int): expert demos per task. Defaults to ``50``.
        K (int): tokens per task. Defaults to :data:`RECIPE_K` (``3``: one token per
            behaviour mode of this suite).
        warmup_steps (int): SFT steps per policy. Defaults to
            :data:`RECIPE_WARMUP_STEPS` (``12000``: a converged warm-up).
        selector_warmup_steps (int): the selector's cross-entropy steps. Defaults to ``300``.
        seed (int): seeds demos, tokens, warm-up and selector. Defaults to ``0``.
        baseline (bool): also warm up the ``use_token=False`` policy (mode ``grpo``).
            Defaults to ``True``.
        token_policy (bool): warm up the token-conditioned policy (modes ``uniform``,
            ``extoken``, ``selector_only``). Defaults to ``True``. Two processes, one
            with ``baseline=False`` and one with ``token_policy=False``, can fill one
            cache on two cores (after one of them has made the demos and the book).
        path (path, optional): cache folder. It records the settings its demos and book
            came from (``prepare_rl.json``) and refuses other ones.
        progress (bool or str): bars at a terminal, log lines elsewhere (``"lines"``: always,
            ``False``: none). Defaults to ``True``.
        demo_modes (str): ``"sample"`` (default; one mode per train init state) or
            ``"all"`` (every feasible mode of each), see
            :func:`~torchrl_extoken.envs.generate_demos`.
        blocked_tokens (str): ``"none"`` (default) or ``"fallback"`` (needs
            ``demo_modes="all"``), see :func:`~torchrl_extoken.recipes.make_warmup`.
        demos_used (str): ``"all"`` (default: the base SFT on every demo) or
            ``"subset"`` (the paper's few-shot SFT on ``per_cluster`` demos per token,
            :data:`FEW_SHOT_START`); the tokens are fitted on every demo either way.
        per_cluster (int, optional): demos per token with ``demos_used="subset"``
            (default: the suite's, 2, or 6 for ``long``).
        device (str): where the policies' warm-up SFT runs (``"cpu"``, ``"cuda"``,
            ``"cuda:N"``, ``"auto"``); the policies come back on the CPU, where the envs
            are. Not part of the cache's identity. Defaults to ``"cpu"``.

    Returns:
        an :class:`RLStart`.

    Raises:
        ValueError: for a cache folder made with other demo settings or whose record
            (``prepare_rl.json``) is unreadable or of another layout (naming the file), or
            demos whose state or action width or task ids do not fit the env.

    Example:
        >>> start = prepare_rl("spatial", tasks=[0], demos_per_task=4, warmup_steps=2,
        ...                    selector_warmup_steps=2, K=2, progress=False)
        >>> sorted(start.warmup.policies), start.selector.num_tokens
        (['baseline', 'extoken'], 2)
    """
    check_arguments(PREPARE_RL_ARGUMENTS, demos_per_task=demos_per_task,
                    warmup_steps=warmup_steps, selector_warmup_steps=selector_warmup_steps,
                    seed=seed, baseline=baseline, token_policy=token_policy, progress=progress,
                    demo_modes=demo_modes, blocked_tokens=blocked_tokens, demos_used=demos_used,
                    per_cluster=per_cluster, selector_label_smoothing=selector_label_smoothing,
                    tasks=tasks)
    if not (isinstance(K, str) and K == "auto"):
        check_int("K", K, strict=True)
    resolve_device(device)  # a device that is not there is named before the demos are made
    spec = env_spec(suite)
    if demos is None and spec.suite is None:
        raise ValueError(f"prepare_rl on {spec.name!r} needs demos=: the embedded experts act "
                         "in the embedded suite only (see collect_demos / "
                         "demos_from_trajectories).")
    if demos is not None:
        check_demos_fit(demos, spec)
    path = None if path is None else Path(path)
    if path is not None:
        given = None if demos is None else {"given_demos": {"demos": len(demos),
                                                            "seed": demos.meta.get("seed")},
                                            # the data itself: other demos of the same size
                                            # would reuse a book and warm-up not theirs
                                            "given_demos_sha256": tensordict_digest(demos.td)}
        _check_cache(path, {"suite": spec.name,
                            "tasks": None if tasks is None else list(tasks),
                            "demos_per_task": int(demos_per_task), "seed": int(seed),
                            "demo_modes": demo_modes, "blocked_tokens": blocked_tokens,
                            **(given or {})})
    if demos is None:
        demos = make_demos(spec.name, demos_per_task, seed=seed, tasks=tasks,
                           progress=progress, path=None if path is None else path / "demos",
                           modes=demo_modes)
    book_path = None if path is None else path / f"token_book_K{K}.pt"
    if book_path is not None and book_path.exists():
        # the cached book, not a refit: the cached warm-up was trained on its labels, even
        # if the default encoder has changed since (the book keeps its own config)
        book = TokenBook.load(book_path)
    else:
        book = make_book(demos, K, seed=seed, path=book_path)
    check_one_of("demos_used", demos_used, ("all", "subset"))
    # the step count is in the name: a constant-rate checkpoint resumes to more steps, and
    # one of more steps would be reused; a few-shot SFT names its subset too
    name = f"warmup_K{K}_{int(warmup_steps)}"
    if demos_used == "subset":
        name += f"_subset{per_cluster if per_cluster is not None else 'default'}"
    warmup = make_warmup(demos, book, steps=warmup_steps, seed=seed, instruction="task_id",
                         demos_used=demos_used, per_cluster=per_cluster, decoding="mean",
                         progress=progress, baseline=baseline, token_policy=token_policy,
                         blocked_tokens=blocked_tokens, device=device,
                         checkpoint_dir=None if path is None else path / name)
    selector, selector_result = make_selector(demos, book, steps=selector_warmup_steps,
                                              seed=seed,
                                              label_smoothing=selector_label_smoothing)
    return RLStart(demos, book, warmup, selector, selector_result)

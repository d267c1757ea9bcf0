"""RL recipes: the token selector's warm-up and one GRPO run per trainer mode.

The three modes of :data:`~torchrl_extoken.training.MODES` share one code path,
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

from ..envs.suites import get_suite
from ..modules import TokenSelector
from ..training import MODES, GRPOConfig, GRPOResult, train_grpo
from ..training.selector_warmup import SelectorWarmupResult, warmup_selector
from ..validation import check_one_of
from .factories import WarmupRun

__all__ = ["make_selector", "run_mode", "mode_policy"]


def make_selector(
    demos,
    book,
    *,
    instruction: str = "task_id",
    steps: int = 300,
    lr: float = 3e-3,
    held_out: float = 0.25,
    seed: int = 0,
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
    suite = book.suite or demos.meta.get("suite")
    num_tasks = len(get_suite(suite).tasks) if instruction == "task_id" else None
    selector = TokenSelector(num_tokens=book.K, instruction=instruction, num_tasks=num_tasks,
                             seed=seed, **net_kwargs)
    result = warmup_selector(selector, demos, book, steps=steps, lr=lr, seed=seed,
                             held_out=held_out)
    return selector, result


def mode_policy(mode: str, warmup: WarmupRun):
    """A fresh copy of the warm-up policy that ``mode`` starts RL from.

    Args:
        mode (str): ``"grpo"``, ``"uniform"`` or ``"extoken"``.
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
        mode (str): ``"grpo"``, ``"uniform"`` or ``"extoken"`` (sets ``config.tokens``).
        warmup (WarmupRun): the warm-up policies.
        config (GRPOConfig): the run; its ``tokens`` field is overridden by the mode.

    Keyword Args:
        selector (TokenSelector, optional): the warmed-up selector, required by
            ``"extoken"`` (copied: the given one is left untouched).

    Returns:
        ``(result, trained_policy, trained_selector_or_None)``.

    Example:
        >>> result, policy, selector = run_mode("extoken", run, config,
        ...                                     selector=sel)  # doctest: +SKIP
    """
    actor = mode_policy(mode, warmup)
    config = dataclasses.replace(config, tokens=MODES[mode])
    trained_selector = None
    if mode == "extoken":
        if selector is None:
            raise ValueError("mode 'extoken' needs the warmed-up selector (selector=), see "
                             "make_selector().")
        trained_selector = copy.deepcopy(selector)
    result = train_grpo(config, actor, selector=trained_selector)
    return result, actor, trained_selector

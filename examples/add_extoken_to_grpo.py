"""Add ExToken to a TorchRL GRPO pipeline that is not ours: TinyVLA on ToyVLAEnv.

    python examples/add_extoken_to_grpo.py     # a few seconds (torch.set_num_threads(1))

The pipeline is TorchRL's own ``sota-implementations/vla_grpo`` recipe, toy backend,
written synchronously and small: ``TinyVLA`` (token action head) on ``ToyVLAEnv``
(tracking mode, groups of ``G`` episodes from the same target), ``MultiAction`` +
``ActionTokenizerTransform`` + ``SuccessReward`` + ``StepCounter``, a ``Collector``,
``MCAdvantage`` on the replay buffer, ``ClipPPOLoss`` without a critic. Lines marked
``# [ExToken a/b/c]`` are the three additions; everything else is their pipeline.

(a) **Tokens from your demos.** ``ToyVLAEnv`` has one solution per episode (track the
    target), so the "demos" here come from an oracle with ``K`` *styles*: it reaches the
    target either directly or after a first action offset in one of a few directions.
    Each demo is embedded as its actions relative to the target (a task frame) and
    :func:`~torchrl_extoken.tokens.fit_tokens` clusters them through a
    :class:`~torchrl_extoken.tokens.PrecomputedEncoder`; a short token-conditioned SFT
    of TinyVLA on the demos gives token ``k`` the meaning "behave like cluster ``k``".
(b) **The token in their env and policy.** :class:`ExplorationTokenTransform` draws one
    token per GRPO group at reset and holds it for the episode. ``TinyVLA`` has no
    token input, so :class:`~torchrl_extoken.transforms.TokenInState` appends the token,
    one-hot, to the proprioceptive state, and the policy reads that entry
    (``policy.set_keys(state=...)``): after TinyVLA's state MLP's first layer this is a
    learned token embedding, and TinyVLA's code is untouched.
(c) **The token selector.** The transform's token source is a
    :class:`~torchrl_extoken.modules.TokenSelector` (temperature 2) reading the initial
    state; every ``selector_every`` GRPO steps a
    :class:`~torchrl_extoken.training.SelectorTrainer` runs
    :class:`~torchrl_extoken.objectives.TokenReinforceLoss` on one record per group
    (initial state, token, the group's mean success).
"""

from __future__ import annotations

import dataclasses
import time

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.data.vla import ACTION_TOKENS_KEY, UniformActionTokenizer
from torchrl.envs import (
    ActionTokenizerTransform,
    Compose,
    MultiAction,
    StepCounter,
    SuccessReward,
    ToyVLAEnv,
    TransformedEnv,
)
from torchrl.modules.vla import TinyVLA
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.llm import MCAdvantage

from torchrl_extoken.modules import TokenSelector  # [ExToken c]
from torchrl_extoken.recipes import parse_args_into
from torchrl_extoken.tokens import PrecomputedEncoder, fit_tokens  # [ExToken a]
from torchrl_extoken.training import SelectorTrainer, token_records  # [ExToken c]
from torchrl_extoken.transforms import ExplorationTokenTransform, TokenInState  # [ExToken b]

LOG_PROBS_KEY = ("vla_action", "log_probs")


@dataclasses.dataclass
class Args:
    seed: int = 0
    steps: int = 6
    """GRPO steps"""
    groups: int = 4
    """GRPO groups per step"""
    group_size: int = 4
    """G, episodes per group (same target)"""
    action_dim: int = 2
    chunk_size: int = 2
    """H, actions per decision"""
    max_decisions: int = 4
    """episode length in decisions (StepCounter)"""
    vocab_size: int = 32
    """action-token bins per dimension"""
    lr: float = 3e-4
    num_tokens: int = 3
    """K, exploration tokens"""
    demos: int = 24
    """oracle demos for the tokens"""
    sft_steps: int = 60
    """token-conditioned SFT steps on the demos"""
    selector_every: int = 2
    """GRPO steps between selector updates"""
    selector_lr: float = 3e-3


def make_env(args: Args, tokenizer, seed: int) -> TransformedEnv:
    """Their env: ToyVLAEnv in tracking mode, G consecutive episodes per target."""
    base = ToyVLAEnv(action_dim=args.action_dim, state_dim=2 * args.action_dim,
                     image_shape=(3, 8, 8), success_steps=2, success_tol=0.25,
                     group_repeats=args.group_size, batch_size=[], seed=seed)
    return TransformedEnv(base, Compose(
        MultiAction(stack_rewards=False), ActionTokenizerTransform(tokenizer),
        SuccessReward(), StepCounter(max_steps=args.max_decisions)))


def oracle_demos(args: Args, seed: int) -> TensorDict:
    """Oracle rollouts in ToyVLAEnv with K styles: the first action is the target plus a
    style offset (none, +x, -y, ...), then the target. Returns per-demo decisions."""
    g = torch.Generator().manual_seed(seed)
    env = ToyVLAEnv(action_dim=args.action_dim, state_dim=2 * args.action_dim,
                    success_steps=2, success_tol=0.25, batch_size=[args.demos], seed=seed,
                    image_shape=(3, 8, 8))
    offsets = torch.zeros(args.num_tokens, args.action_dim)
    for k in range(1, args.num_tokens):
        offsets[k, (k - 1) % args.action_dim] = 0.45 * (1 if k % 2 else -1)
    style = torch.randint(args.num_tokens, (args.demos,), generator=g)
    td = env.reset()
    obs, actions = [], []
    for t in range(args.max_decisions * args.chunk_size):
        target = td["observation", "state"][:, args.action_dim:]
        action = target + (offsets[style] if t == 0 else 0.0)
        action = (action + 0.02 * torch.randn(action.shape, generator=g)).clamp(-1, 1)
        obs.append(td.select("observation", "language_instruction").clone())
        actions.append(action)
        td["action"] = action
        td = env.step(td)["next"]
    actions = torch.stack(actions, 1)  # [D, T, A]
    target = obs[0]["observation", "state"][:, args.action_dim:]
    return TensorDict({
        "task_id": torch.zeros(args.demos, dtype=torch.long),
        "success": td["success"].reshape(-1),
        # the task-frame embedding of a demo: its actions relative to the target
        "embedding": (actions[:, :2] - target[:, None]).reshape(args.demos, -1),
        "style": style,
        "first_obs": obs[0],
        "actions": actions,
    }, [args.demos])


def main(argv=None) -> dict:
    args = parse_args_into(Args, argv, description=__doc__.split("\n\n")[0])
    torch.manual_seed(args.seed)
    t0 = time.time()
    tokenizer = UniformActionTokenizer(args.vocab_size, low=-1.0, high=1.0)

    # [ExToken a] tokens: per-task K-means over the demos' trajectory embeddings
    demos = oracle_demos(args, seed=args.seed + 1)
    book = fit_tokens(demos, PrecomputedEncoder("embedding"), K=args.num_tokens, seed=args.seed)
    agree = (book.labels[:, None] == book.labels[None]) == (demos["style"][:, None]
                                                             == demos["style"][None])
    print(f"tokens: K={book.K}, pairwise agreement of clusters with the oracle's styles "
          f"{agree.float().mean():.2f}")

    # their policy; [ExToken b] it reads the state with the token appended
    policy = TinyVLA(action_dim=args.action_dim, chunk_size=args.chunk_size,
                     action_head="tokens", vocab_size=args.vocab_size, hidden_dim=32,
                     log_probs_mode="sequence", return_vla_action_container=False)
    policy.set_keys(state=("observation", "state_and_token"))  # [ExToken b]

    # [ExToken a] token-conditioned SFT: the demo's first chunk, given its cluster's token
    first = demos["first_obs"].clone()
    first["exploration_token"] = book.labels[:, None]
    TokenInState(book)(first)
    sft_target = tokenizer.encode(demos["actions"][:, :args.chunk_size])
    with torch.no_grad():
        policy(first[:2].clone())  # materialise TinyVLA's lazy layers
    sft_optim = torch.optim.Adam(policy.parameters(), lr=3e-3)
    for _ in range(args.sft_steps):
        nll = -policy.get_dist(first.clone()).log_prob(sft_target).mean()
        sft_optim.zero_grad()
        nll.backward()
        sft_optim.step()
    print(f"token-conditioned SFT: NLL per chunk {nll.item():.2f}")

    # [ExToken c] the selector: initial state -> token (zero head: starts uniform)
    selector = TokenSelector(num_tokens=book, state_dim=2 * args.action_dim,
                             instruction="none", hidden_dim=32, seed=args.seed)
    selector_trainer = SelectorTrainer(selector, update_every=args.selector_every,
                                       lr=args.selector_lr, num_tokens=book)

    env = make_env(args, tokenizer, seed=args.seed)
    env.append_transform(ExplorationTokenTransform(  # [ExToken b]
        book, source="selector", selector=selector, assignment="per_group", seed=args.seed))
    env.append_transform(TokenInState(book))  # [ExToken b]

    # their GRPO: collector of whole episodes, group advantages on the buffer, ClipPPOLoss
    episodes = args.groups * args.group_size
    collector = Collector(env, policy, frames_per_batch=episodes * args.max_decisions,
                          total_frames=-1, trajs_per_batch=episodes, traj_format="cat")
    buffer = ReplayBuffer(storage=LazyTensorStorage(episodes * args.max_decisions),
                          sampler=SamplerWithoutReplacement(), batch_size=episodes)
    buffer.append_transform(MCAdvantage(grpo_size=args.group_size, prompt_key="group_id"))
    loss_module = ClipPPOLoss(actor_network=policy, critic_network=None,
                              clip_epsilon=(0.2, 0.28), entropy_bonus=False)
    loss_module.set_keys(action=ACTION_TOKENS_KEY, sample_log_prob=LOG_PROBS_KEY,
                         advantage="advantage")
    optim = torch.optim.AdamW(loss_module.parameters(), lr=args.lr)

    history = []
    for step, batch in enumerate(collector):
        ends = batch["next", "done"].reshape(-1)
        success = batch["next", "success"].reshape(-1)[ends].float().mean().item()
        # [ExToken c] one selector record per group: its initial state, token, mean success
        selector_trainer.add_records(token_records(batch, in_keys=[("observation", "state")]))
        buffer.empty()
        buffer.extend(batch)
        for minibatch in buffer:
            loss = loss_module(minibatch)["loss_objective"]
            optim.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(loss_module.parameters(), 1.0)
            optim.step()
        selector_metrics = selector_trainer.step(step)  # [ExToken c]
        history.append({"step": step, "success": success, "decisions": len(buffer),
                        "selector": selector_metrics})
        line = f"step {step}: success {success:.2f}, {len(buffer)} decisions trained"
        if selector_metrics is not None:
            line += (f"; selector update on {selector_metrics['num_records']} records, "
                     f"baseline {selector_metrics['baseline']:.2f}")
        print(line)
        if step + 1 == args.steps:
            break
    collector.shutdown()
    print(f"done in {time.time() - t0:.1f}s")
    return {"history": history, "book": book, "selector": selector, "policy": policy}


if __name__ == "__main__":
    main()

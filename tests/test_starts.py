"""StartDrawer: the (task, init state, group) plumbing the three GRPO envs share."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_extoken.envs.starts import (
    InstructionCache,
    StartDrawer,
    check_grouping,
    reset_env_ids,
)

ALL = np.arange(8)


def test_bad_ids_are_named_with_their_sub_envs():
    starts = StartDrawer(4, [0, 3], 5)
    with pytest.raises(ValueError, match=r"task_ids must hold -1 \(choose as usual\) or one of "
                                         r"this env's tasks \[0, 3\] .*got \[1\] at sub-env\(s\) \[2\]"):
        starts.set_targets([0, 3, 1, -1])
    with pytest.raises(ValueError, match=r"init_ids .*\[0, 5\).*got \[-2, 5\] at sub-env\(s\) \[0, 3\]"):
        starts.set_targets(None, [-2, 0, 4, 5])
    with pytest.raises(ValueError, match=r"task_ids must hold one id per sub-env \(4\), got shape \(3,\)"):
        starts.set_targets([0, 0, 0])
    with pytest.raises(TypeError, match="init_ids must be an integer tensor"):
        starts.set_targets(None, [0.0, 1.0, 2.0, 3.0])
    # a failed call stores nothing: the next draw is the env's own
    starts.draw(np.arange(4))
    assert set(starts.task.tolist()) <= {0, 3}
    # the env's own wording
    gym_like = StartDrawer(2, [0, 1], 3, task_text="a task id of this env in [0, 2)")
    with pytest.raises(ValueError, match=r"a task id of this env in \[0, 2\) .*got \[2\]"):
        gym_like.set_targets([2, 0])


def test_per_task_counts_bound_each_sub_env():
    starts = StartDrawer(2, [0, 1], {0: 5, 1: 3})
    starts.set_targets([0, -1], [4, 2])  # task 0 has 5 states, and 2 < 3 for any task
    with pytest.raises(ValueError, match=r"got \[3\] at sub-env\(s\) \[0\]; the bound there is \[3\]"):
        starts.set_targets([1, -1], [3, 2])  # task 1 has 3 states
    with pytest.raises(ValueError, match=r"n = \[3, 5\] init states per task.*the bound there is \[3\]"):
        starts.set_targets([-1, -1], [0, 3])  # task not forced: the fewest states bound it
    # a drawn init id out of range for a forced task with fewer states is refused
    starts = StartDrawer(1, [0, 1], {0: 50, 1: 1}, init_state_mode="cycle")
    starts.draw(np.arange(1))  # (0, 0)
    starts.draw(np.arange(1))  # (0, 1)
    starts.set_targets([1])
    with pytest.raises(ValueError, match=r"init id 2 is out of range for task 1, which has 1"):
        starts.draw(np.arange(1))


def test_minus_one_keeps_the_env_choice():
    plain = StartDrawer(8, [0, 2, 4], 10, group_repeats=2)
    forced = StartDrawer(8, [0, 2, 4], 10, group_repeats=2)
    plain.set_seed(3), forced.set_seed(3)
    plain.draw(ALL)
    forced.set_targets([-1] * 8, [-1] * 8)
    forced.draw(ALL)
    for key in ("task", "init", "group"):
        np.testing.assert_array_equal(getattr(plain, key), getattr(forced, key))
    # forcing one id leaves the other, and the other sub-envs, as drawn
    plain.draw(ALL)
    forced.set_targets([4, -1, -1, -1, -1, -1, -1, -1], [-1, -1, 7, -1, -1, -1, -1, -1])
    forced.draw(ALL)
    assert forced.task[0] == 4 and forced.init[0] == plain.init[0]
    assert forced.init[2] == 7 and forced.task[2] == plain.task[2]
    np.testing.assert_array_equal(forced.task[1:], plain.task[1:])
    np.testing.assert_array_equal(forced.group, plain.group)
    # the targets are one-shot
    plain.draw(ALL), forced.draw(ALL)
    np.testing.assert_array_equal(forced.task, plain.task)
    np.testing.assert_array_equal(forced.init, plain.init)


def test_reset_entries_take_precedence_over_the_targets():
    starts = StartDrawer(2, [0, 1], 10, init_state_mode="cycle")
    starts.set_targets([1, 1], [5, 6])
    td = TensorDict({"reset_init_id": torch.tensor([[2], [-1]])}, batch_size=[2])
    starts.draw(np.arange(2), td)
    assert starts.task.tolist() == [1, 1]  # from the targets
    assert starts.init.tolist() == [2, 1]  # entry, then the cycle's own (slot 1)
    with pytest.raises(ValueError, match=r"reset_task_id must hold -1 .*got \[-5\]"):
        starts.draw(np.arange(2), TensorDict({"reset_task_id": torch.tensor([[-5], [0]])}, [2]))


@pytest.mark.parametrize("mode", ["random", "cycle"])
def test_groups_share_starts_even_when_members_reset_apart(mode):
    starts = StartDrawer(8, [0, 1, 2], 20, init_state_mode=mode, group_repeats=4,
                         group_id_offset=100)
    starts.set_seed(9)
    starts.draw(ALL)
    first = (starts.task.copy(), starts.init.copy(), starts.group.copy())
    for arr in first:
        assert (arr[:4] == arr[0]).all() and (arr[4:] == arr[4]).all()
    assert first[2][0] != first[2][4] and first[2][0] - 100 == (9 << 40)
    # members of block 0 start their second episode at different resets: same start
    starts.draw(np.array([0, 5]))
    starts.draw(np.array([1, 2, 3, 4, 6, 7]))
    for arr in (starts.task, starts.init, starts.group):
        assert (arr[:4] == arr[0]).all() and (arr[4:] == arr[4]).all()
    assert starts.episodes.tolist() == [2] * 8
    # and a reseed replays them
    again = StartDrawer(8, [0, 1, 2], 20, init_state_mode=mode, group_repeats=4,
                        group_id_offset=100)
    again.set_seed(9)
    again.draw(ALL)
    for a, b in zip(first, (again.task, again.init, again.group)):
        np.testing.assert_array_equal(a, b)


def test_cycle_walks_every_pair_in_order():
    starts = StartDrawer(1, [4, 1], {4: 2, 1: 3}, init_state_mode="cycle")
    seen = []
    for _ in range(6):
        starts.draw(np.arange(1))
        seen.append((int(starts.task[0]), int(starts.init[0])))
    assert seen == [(4, 0), (4, 1), (1, 0), (1, 1), (1, 2), (4, 0)]


def test_entries_are_copies_and_helpers():
    starts = StartDrawer(2, [3], 4, init_state_mode="cycle")
    starts.draw(np.arange(2))
    entries = starts.entries()
    starts.draw(np.arange(2))
    assert entries["init_id"].squeeze(-1).tolist() == [0, 1]
    assert all(v.dtype == torch.int64 and v.shape == (2, 1) for v in entries.values())
    td = TensorDict({"_reset": torch.tensor([[False], [True]])}, batch_size=[2])
    assert reset_env_ids(td, 2).tolist() == [1]
    with pytest.raises(ValueError, match="num_envs=6 must be a multiple of group_repeats=4"):
        check_grouping(6, 4)
    with pytest.raises(ValueError, match="group_repeats must be an integer >= 1"):
        check_grouping(6, 0)
    cache = InstructionCache({3: "a", 5: "b"}, 2)
    one = cache(np.array([3, 3]))
    assert cache(np.array([3, 3])) is one and one.data == "a"
    assert cache(np.array([5, 3])).tolist() == ["b", "a"]

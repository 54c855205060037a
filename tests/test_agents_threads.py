"""The agents' thread setting: scoped to their own ``learn`` / ``predict``, restored afterwards."""

from __future__ import annotations

from typing import Any

import pytest
import torch
from stable_baselines3.common.callbacks import BaseCallback

from mbrl_agents.agents import MBPO, PETS
from mbrl_agents.threads import resolve_threads, torch_threads

TINY = {"ensemble": {"members": 2, "hidden": (16, 16), "epochs": 2}, "learning_starts": 20}
SETTINGS: dict[str, tuple[type[Any], dict[str, Any]]] = {
    "pets": (PETS, {**TINY, "horizon": 4, "population": 8, "iterations": 1, "particles": 2,
                    "planner_config": {"num_elites": 2}, "refit_every": 20}),
    "mbpo": (MBPO, {**TINY, "model_train_freq": 20, "batch_size": 8, "rollouts_per_step": 4,
                    "gradient_steps": 1, "policy_kwargs": {"net_arch": [8]}}),
}


class RecordThreads(BaseCallback):
    """Records torch's thread count at every env step of ``learn``."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: set[int] = set()

    def _on_step(self) -> bool:
        self.seen.add(torch.get_num_threads())
        return True


@pytest.fixture()
def two_threads() -> Any:
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize("name", list(SETTINGS))
def test_auto_runs_learn_and_predict_on_one_thread_and_restore_the_caller_s(name: str,
                                                                            two_threads: None) -> None:
    cls, kwargs = SETTINGS[name]
    agent = cls("Pendulum-v1", seed=0, **kwargs)
    record = RecordThreads()
    agent.learn(40, callback=record)
    assert record.seen == {1}
    assert torch.get_num_threads() == 2
    seen: list[int] = []
    target = agent.policy if name == "pets" else agent.policy.actor
    original = target.forward if name == "mbpo" else target._plan

    def spy(*args: Any, **kw: Any) -> Any:
        seen.append(torch.get_num_threads())
        return original(*args, **kw)

    if name == "mbpo":
        target.forward = spy  # type: ignore[method-assign]
    else:
        target._plan = spy  # type: ignore[method-assign]
    agent.predict(agent.get_env().reset())
    assert seen == [1] and torch.get_num_threads() == 2


def test_none_leaves_torch_alone_and_a_count_is_used(two_threads: None) -> None:
    cls, kwargs = SETTINGS["pets"]
    for threads, expected in ((None, {2}), (3, {3})):
        record = RecordThreads()
        cls("Pendulum-v1", seed=0, threads=threads, **kwargs).learn(25, callback=record)
        assert record.seen == expected and torch.get_num_threads() == 2


def test_resolve_threads_and_bad_values() -> None:
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert resolve_threads("auto", cpu) == 1 and resolve_threads("auto", cuda) is None
    assert resolve_threads(None, cpu) is None and resolve_threads(4, cpu) == 4
    for bad in (0, -1, "many"):
        with pytest.raises(ValueError, match="threads"):
            resolve_threads(bad, cpu)
    with pytest.raises(ValueError, match="threads"):
        PETS("Pendulum-v1", threads=0)


def test_torch_threads_restores_after_an_exception(two_threads: None) -> None:
    with pytest.raises(RuntimeError), torch_threads(1):
        assert torch.get_num_threads() == 1
        raise RuntimeError("boom")
    assert torch.get_num_threads() == 2

"""Reward terms that compose: each writes its own key, the reward is the sum of the terms present.

Every reward transform of this package (:class:`~infogail_trl.transforms.CriticReward`,
:class:`~infogail_trl.transforms.PosteriorReward`,
:class:`~infogail_trl.transforms.RewardAugmentation`) is a *term*. In the next tensordict:

- ``("reward_terms", <term>)``: each term's value, ``[..., 1]`` (``"critic"``, ``"info"``,
  ``"env"`` by default);
- ``"env_reward"``: the environment's own reward, moved there by the first term that touches a
  step and never changed after; it counts in the reward only through
  :class:`~infogail_trl.transforms.RewardAugmentation`;
- ``"reward"``: the sum of the terms present, always in the same order (critic, info, env, then
  any other by name), so that any order of the transforms gives the same bits.

A term applied again *replaces* its own value (idempotent: with the same networks, a no-op), so a
batch can be re-scored after the critic and posterior updates; it is never counted twice. Two
transforms writing the same term inside one env are refused when the env's specs are built.
Transforms that read or change the reward (``RewardSum``, ``RewardScaling``, ...) go after the
terms: a later term recomputes the reward from the terms.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform

from infogail_trl.modules.posterior import InputKeyError, describe_module, module_inputs

__all__ = ["TERMS_KEY", "TERM_ORDER", "RewardTermTransform", "critic_score", "total_reward"]

TERMS_KEY = "reward_terms"
TERM_ORDER = ("critic", "info", "env")


def _term_rank(name: NestedKey) -> tuple[int, str]:
    rank = TERM_ORDER.index(name) if name in TERM_ORDER else len(TERM_ORDER)
    return rank, str(name)


def total_reward(terms: TensorDictBase) -> torch.Tensor:
    """The sum of the reward terms in ``terms``, in the fixed order critic, info, env, others.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from infogail_trl.transforms._learned_reward import total_reward
        >>> terms = TensorDict(env=torch.ones(2, 1), critic=torch.full((2, 1), 2.0),
        ...                    batch_size=[2])
        >>> total_reward(terms).flatten().tolist()
        [3.0, 3.0]
    """
    names = sorted(terms.keys(True, True), key=_term_rank)
    if not names:
        raise ValueError("total_reward: no reward term to add")
    total = terms.get(names[0]).clone()
    for name in names[1:]:
        total = total + terms.get(name)
    return total


def critic_score(
    critic: TensorDictModuleBase,
    tensordict: TensorDictBase,
    *,
    score_key: NestedKey,
    owner: str,
    what: str = "",
) -> torch.Tensor:
    """D(s, a) of every pair of ``tensordict``, shape ``[*batch_size, 1]``, checked.

    Missing inputs, a missing output and a score that is not ``[..., 1]`` raise errors naming
    ``owner``, the critic, the key and the expected shape. Shared by
    :class:`~infogail_trl.transforms.CriticReward` and
    :class:`~infogail_trl.objectives.CriticLoss`.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from infogail_trl.transforms._learned_reward import critic_score
        >>> d = TensorDictModule(torch.nn.Linear(3, 2), in_keys=["x"], out_keys=["score"])
        >>> critic_score(d, TensorDict(x=torch.zeros(4, 3), batch_size=[4]), score_key="score",
        ...              owner="Demo")
        Traceback (most recent call last):
        ...
        ValueError: Demo: the critic TensorDictModule(in_keys=['x'], out_keys=['score']) wrote 'score' of shape (4, 2); expected (4, 1) (one score per (s, a) pair)
    """  # noqa: E501
    keys = list(critic.in_keys)
    inputs = module_inputs(critic, tensordict, keys, owner=owner, role="critic", what=what)
    score = critic(inputs).get(score_key, None)
    if score is None:
        raise InputKeyError(
            f"{owner}: the critic {describe_module(critic)} did not write {score_key!r}; pass "
            "score_key=<the key of its score>"
        )
    expected = (*tensordict.batch_size, 1)
    if tuple(score.shape) != expected:
        raise ValueError(
            f"{owner}: the critic {describe_module(critic)} wrote {score_key!r} of shape "
            f"{tuple(score.shape)}; expected {expected} (one score per (s, a) pair)"
        )
    return score


class RewardTermTransform(Transform):
    """Base of the reward terms: writes its term, keeps the env's reward, sums the terms.

    Subclasses implement :meth:`term` (from the tensordict holding ``(s, a, c)`` and the env's
    reward); the value, ``[..., 1]``, goes to ``("next", terms_key, term_key)`` and the reward
    ``("next", reward_key)`` becomes the sum of all terms there (see the module docstring).

    Inside an env the term is computed in ``_step`` (it needs the action); on a collected batch
    (``transform(batch)``) it reads the root entries and writes into ``batch["next"]``. Specs:
    the reward becomes :class:`~torchrl.data.Unbounded` (same shape, dtype, device); the kept env
    reward and the term are declared as observations (``Unbounded``), zero at reset, so that
    collectors and value estimators still see a single reward key.
    """

    def __init__(
        self,
        *,
        term_key: str,
        reward_key: NestedKey = "reward",
        env_reward_key: NestedKey = "env_reward",
        terms_key: NestedKey = TERMS_KEY,
    ) -> None:
        super().__init__(in_keys=[], out_keys=[reward_key, env_reward_key, (terms_key, term_key)])
        self.term_key = term_key
        self.reward_key = reward_key
        self.env_reward_key = env_reward_key
        self.terms_key = terms_key

    def term(
        self, tensordict: TensorDictBase, env_reward: torch.Tensor
    ) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def _term_path(self) -> tuple:
        terms = self.terms_key if isinstance(self.terms_key, tuple) else (self.terms_key,)
        return (*terms, self.term_key)

    def _write(self, inputs: TensorDictBase, next_td: TensorDictBase) -> None:
        name = type(self).__name__
        env_reward = next_td.get(self.env_reward_key, None)
        first = env_reward is None
        if first:
            env_reward = next_td.get(self.reward_key, None)
            if env_reward is None:
                raise InputKeyError(
                    f"{name}: no reward under {self.reward_key!r} (nor a kept "
                    f"{self.env_reward_key!r}) in the next tensordict "
                    f"(keys: {sorted(map(str, next_td.keys(True, True)))})"
                )
        # The term is computed before anything is written: a failing term leaves the batch as is.
        with torch.no_grad():
            term = self.term(inputs, env_reward).to(env_reward.dtype)
        if term.shape != env_reward.shape:
            if term.numel() != env_reward.numel():
                raise ValueError(
                    f"{name}: the {self.term_key!r} term has shape {tuple(term.shape)}; the "
                    f"reward {self.reward_key!r} has shape {tuple(env_reward.shape)}"
                )
            term = term.reshape(env_reward.shape)
        if first:
            next_td.set(self.env_reward_key, env_reward.clone())
        next_td.set(self._term_path, term)
        next_td.set(self.reward_key, total_reward(next_td.get(self.terms_key)))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._write(tensordict, next_tensordict)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Apply to a collected batch: reads ``(s, a, c)`` at the root, writes into ``next``."""
        next_td = tensordict.get("next", None)
        if next_td is None:
            raise InputKeyError(
                f"{type(self).__name__}: the batch has no 'next' entry; expected a collected "
                "batch with ('next', 'reward')"
            )
        self._write(tensordict, next_td)
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        # Like RewardSum's episode reward: the kept env reward and the term are observation-like
        # entries, so reset states carry them too (zero: nothing received yet).
        present = tensordict_reset.keys(True)
        missing = [k for k in (self.env_reward_key, self._term_path) if k not in present]
        if missing and self.parent is not None:
            spec = self._reward_entry(self.parent.full_reward_spec)
            for key in missing:
                tensordict_reset.set(
                    key, torch.zeros(spec.shape, dtype=spec.dtype, device=spec.device)
                )
        return tensordict_reset

    # ------------------------------------------------------------------ specs
    def _reward_entry(self, reward_spec: Composite) -> TensorSpec:
        spec = reward_spec.get(self.reward_key, None)
        if spec is None:
            raise InputKeyError(
                f"{type(self).__name__}: the env has no reward {self.reward_key!r} (reward keys: "
                f"{list(reward_spec.keys(True, True))}); pass reward_key="
            )
        return spec

    def _unbounded(self, reward_spec: Composite) -> Unbounded:
        spec = self._reward_entry(reward_spec)
        return Unbounded(shape=spec.shape, dtype=spec.dtype, device=spec.device)

    def _add_observation_specs(
        self, observation_spec: Composite, reward_spec: Composite
    ) -> Composite:
        present = observation_spec.keys(True)
        if self._term_path in present:
            raise ValueError(
                f"{type(self).__name__}: the reward term {self._term_path!r} is already written by "
                "an earlier transform of this env; a term counts once: remove one, or give it "
                "another term_key="
            )
        if self.env_reward_key not in present:
            observation_spec[self.env_reward_key] = self._unbounded(reward_spec)
        observation_spec[self._term_path] = self._unbounded(reward_spec)
        return observation_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        parent = self.parent
        if parent is None:
            return observation_spec
        return self._add_observation_specs(observation_spec, parent.full_reward_spec)

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        reward_spec[self.reward_key] = self._unbounded(reward_spec)
        return reward_spec

    def transform_output_spec(self, output_spec: Composite) -> Composite:
        # The observation entries are built from the reward spec *before* this transform.
        output_spec = output_spec.clone()
        reward_spec = output_spec["full_reward_spec"]
        output_spec["full_observation_spec"] = self._add_observation_specs(
            output_spec["full_observation_spec"], reward_spec
        )
        output_spec["full_reward_spec"] = self.transform_reward_spec(reward_spec)
        return output_spec

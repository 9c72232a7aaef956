"""The baseline zoo by name: :func:`make_policy` builds a classical policy of
:mod:`formation_env.policies.reference` (tuned or not) or the privileged oracle
(:mod:`formation_env.policies.oracle`)."""

from __future__ import annotations

from collections.abc import Mapping

from formation_env.policies.oracle import OraclePolicy
from formation_env.policies.reference import (
    CLASSICAL,
    EXTRA_KEYS,
    GAIN_KEYS,
    scenario_of,
    tuned_parameters,
)
from formation_env.scenario import load_scenario

PRIVILEGED = ("oracle",)  # policies that read env.privileged(): not deployable, headroom only


def make_policy(name: str, env, tuned: bool = False, parameters: Mapping | None = None):
    """A classical policy by its name in ``CLASSICAL``, acting on ``env``'s scenario, or the
    privileged ``"oracle"`` (:class:`formation_env.policies.oracle.OraclePolicy`: the tuned
    reference gains, or ``parameters``, plus exact feed-forward; ``tuned`` is ignored; built
    from an env it reads that env's ``privileged()``, else it must be bound with ``bind``).

    ``parameters`` (or, with ``tuned=True``, the scenario's shipped tuned table for ``name``)
    sets the controller's gains ``k``, ``K``, ``repulsion_gain`` and the policy's own
    ``alpha`` / ``ki``; the env itself is not changed."""
    if name == "oracle":
        return OraclePolicy(env, parameters)
    if name not in CLASSICAL:
        raise ValueError(f"policy: expected one of {sorted(CLASSICAL) + list(PRIVILEGED)}, "
                         f"got {name!r}")
    if tuned and parameters is None:
        table = tuned_parameters(env)
        if name not in table:
            raise ValueError(f"tuned: no tuned gains for {name!r} on scenario "
                             f"{scenario_of(env).name!r} (run python -m baselines.tune)")
        parameters = table[name]
    if not parameters:
        return CLASSICAL[name](env)
    allowed = GAIN_KEYS + EXTRA_KEYS[name]
    unknown = sorted(set(parameters) - set(allowed))
    if unknown:
        raise ValueError(f"parameters: unknown keys {unknown} for {name!r}; allowed: "
                         f"{list(allowed)}")
    gains = {k: parameters[k] for k in GAIN_KEYS if k in parameters}
    scenario = scenario_of(env)
    source = load_scenario(scenario, control=gains) if gains else scenario
    return CLASSICAL[name](source, **{k: parameters[k] for k in EXTRA_KEYS[name]
                                     if k in parameters})

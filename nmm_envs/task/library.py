"""The scenario library: every scenario name the package, its CLIs and its suites accept.

Names: ``"example_a"``, ``"example_b"`` (the paper's) and ``"procedural:SEED"`` (one fixed
procedural scenario, :func:`~nmm_envs.task.procedural.procedural`). The one place where a
name becomes a :class:`~nmm_envs.task.scenario.Scenario`.
"""

from __future__ import annotations

from .scenario import Scenario, example_a, example_b

__all__ = ["SCENARIOS", "resolve_scenario"]

SCENARIOS = {"example_a": example_a, "example_b": example_b}
"""The named scenario factories (the procedural family is ``"procedural:SEED"``)."""


def resolve_scenario(scenario, **procedural_overrides) -> Scenario:
    """A Scenario from a name (``"example_a"``, ``"example_b"``, ``"procedural:SEED"``).

    ``procedural_overrides`` (e.g. ``n_robots=4``) go to
    :func:`~nmm_envs.task.procedural.procedural` for ``"procedural:SEED"`` names.
    """
    if isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, str):
        if scenario in SCENARIOS:
            return SCENARIOS[scenario]()
        if scenario.startswith("procedural:"):
            try:
                seed = int(scenario.split(":", 1)[1])
            except ValueError:
                raise ValueError(
                    f"bad procedural scenario name {scenario!r}; use 'procedural:SEED'"
                ) from None
            from .procedural import procedural

            return procedural(seed, **procedural_overrides)
        raise ValueError(
            f"unknown scenario {scenario!r}; choose one of {sorted(SCENARIOS)}, 'procedural:SEED' "
            "or pass a Scenario"
        )
    raise TypeError(f"scenario must be a name or a Scenario, got {type(scenario).__name__}")

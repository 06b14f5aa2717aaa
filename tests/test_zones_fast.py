"""The fast zone decision (:func:`cav_core.zones.decide`) equals the plain transcription of the
rule it replaced (``tests/zones_reference.py``) field for field, bit for bit: on random states of
random junctions, with ties and overdue vehicles made likely, and on every step of real episodes
of the environment (which the recorded trace, ``tests/test_road_side_trace.py``, checks too)."""

from __future__ import annotations

import random
from dataclasses import asdict

import pytest

from cav_core.zones import DRIVERS, Participant, ZoneDecision, ZoneTable, decide
from tests.zones_reference import reference_decide


def random_table(rng: random.Random, n: int) -> ZoneTable:
    """A symmetric conflict pattern with zones of random length, some before the stop line."""
    zones: list[list[tuple[float, float] | None]] = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1, n):
            if rng.random() < 0.6:
                for a, b in ((i, j), (j, i)):
                    start = rng.choice([-1.0, 0.0, 2.0, rng.uniform(-2.0, 20.0)])
                    zones[a][b] = (start, start + rng.choice([0.0, 3.0, rng.uniform(0.0, 8.0)]))
    return ZoneTable(tuple(tuple(row) for row in zones), rng.choice([4.0, 5.0]))


def random_participants(rng: random.Random, n_slots: int) -> list[Participant]:
    """Up to a dozen participants; positions and speeds drawn from few values so that ties in
    slack, zone starts and remaining distances happen."""
    count = rng.randint(0, 12)
    return [
        Participant(
            f"v{k}", rng.randrange(n_slots),
            rng.choice([-30.0, -8.0, -2.0, 0.0, 1.5, 4.0, 9.0, 14.0, 25.0, rng.uniform(-40, 30)]),
            rng.choice([0.0, 0.0, 3.0, 8.0, 15.0, rng.uniform(0.0, 15.0)]),
            rng.choice(DRIVERS),
        )
        for k in range(count)
    ]


def same(a: ZoneDecision, b: ZoneDecision) -> bool:
    return asdict(a) == asdict(b)


@pytest.mark.parametrize("seed", range(6))
def test_fast_decision_equals_the_reference_on_random_states(seed: int) -> None:
    rng = random.Random(seed)
    for _ in range(400):
        n = rng.choice([2, 4, 8])
        table = random_table(rng, n)
        participants = random_participants(rng, n)
        ids = [p.vid for p in participants]
        previous = [*rng.sample(ids, k=rng.randint(0, len(ids))), "gone"]
        overdue = rng.sample(ids, k=rng.randint(0, min(2, len(ids))))
        brake = rng.choice([4.5, 7.5])
        args = (participants, table, previous, brake, overdue, rng.choice([13.89, 15.0]))
        fast, slow = decide(*args), reference_decide(*args)
        assert same(fast, slow), (participants, table)
        # Obstacle values are floats computed the same way: equal, not merely close.
        assert list(fast.obstacle_m.items()) == list(slow.obstacle_m.items())


def test_fast_decision_refuses_what_the_reference_refuses() -> None:
    table = random_table(random.Random(1), 4)
    twice = [Participant("a", 0, 0.0, 1.0, "policy"), Participant("a", 1, 0.0, 1.0, "policy")]
    bad_slot = [Participant("a", 9, 0.0, 1.0, "policy")]
    nan = [Participant("a", 0, float("nan"), 1.0, "policy")]
    for participants, message in ((twice, "listed twice"), (bad_slot, "out of range"),
                                  (nan, "NaN")):
        for rule in (decide, reference_decide):
            with pytest.raises(ValueError, match=message):
                rule(participants, table)


def test_fast_decision_equals_the_reference_on_real_episodes() -> None:
    """Every step of warm, dense episodes under the zone road side, decided both ways from the
    same inputs (the road side itself runs the fast rule)."""
    import sim_bridge.road_side as road_side
    from cav_nodes.policies import TeamPolicy
    from sim_bridge.config import EnvConfig
    from sim_bridge.env import IntersectionEnv

    calls: list[tuple[ZoneDecision, ZoneDecision]] = []
    fast_rule = road_side.decide

    def both(*args: object, **kwargs: object) -> ZoneDecision:
        fast = fast_rule(*args, **kwargs)  # type: ignore[arg-type]
        calls.append((fast, reference_decide(*args, **kwargs)))  # type: ignore[arg-type]
        return fast

    env = IntersectionEnv(EnvConfig.from_kwargs(density=300, warmup_steps=100, episode_steps=150))
    team = TeamPolicy.build("accelerate")
    try:
        road_side.decide = both  # type: ignore[assignment]
        for seed in (3, 4):
            env.reset(seed=seed)
            while not env.done:
                env.step(team.act(env.get_obs(), env.get_avail_actions(), env.holders))
    finally:
        road_side.decide = fast_rule  # type: ignore[assignment]
        env.close()
    assert len(calls) >= 2 * 250
    assert sum(len(fast.order) for fast, _ in calls) > 5 * len(calls)  # busy junctions
    assert sum(len(fast.held) for fast, _ in calls) > 0
    for fast, slow in calls:
        assert same(fast, slow)

"""A mission with a hand-held sensor: the ground asks where to measure, a person answers.

``next_point()`` says where to put the sensor (cm on the 20 x 30 cm field); ``tell(x, y,
value)`` hands the reading back.  Here a function stands in for the person: it reads a simulated
scene at the point it is shown.  With ``--by-hand`` you are the person: type each reading.

    python examples/hand_held.py                  # the stand-in person, a simulated circle
    python examples/hand_held.py --by-hand        # you type the readings (1 white, 0 black)
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

from ground import Mission, MissionConfig, MissionResult, SceneSource, simulated_scene

Reader = Callable[[float, float], float]
"""``read(x_cm, y_cm) -> value``: whoever takes the reading at a point."""


def simulated_person(shape: str, params: tuple[float, ...], seed: int) -> Reader:
    """A person reading the light level of a simulated scene (its sensor noise seeded)."""
    sensor = SceneSource(simulated_scene(shape, params), seed=seed)
    return lambda x_cm, y_cm: sensor.measure(x_cm, y_cm).value


def keyboard_person(x_cm: float, y_cm: float) -> float:
    """You: put the sensor at (x, y) and type what it reads."""
    return float(input(f"reading at x = {x_cm:.2f} cm, y = {y_cm:.2f} cm? "))


def main(read: Reader, *, seed: int = 7, max_measurements: int = 200) -> MissionResult:
    """Run an ask/tell mission whose readings come from ``read``; print its progress."""
    mission = Mission(MissionConfig(seed=seed, max_measurements=max_measurements))
    while (point := mission.next_point()) is not None:
        value = read(*point)
        mission.tell(*point, value)
        post = mission.posterior()  # given every reading so far
        guess = ", ".join(f"{k}={m:.2f}±{s:.2f}"
                          for k, m, s in zip(post.names, post.mean, post.sd, strict=True))
        print(f"reading {mission.n:3d} at ({point[0]:5.2f}, {point[1]:5.2f}): {value:6.3f}"
              f"  -> {guess}")
    result = mission.result
    assert result is not None
    est = ", ".join(f"{k}={p['mean']:.2f}±{p['sd']:.2f} {p['unit']}"
                    for k, p in result.estimate["params"].items())
    print(f"result: {result.stop_reason} after {result.n_measurements} readings: {est}")
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--by-hand", action="store_true", help="type the readings yourself")
    parser.add_argument("--seed", type=int, default=7, help="mission seed (default 7)")
    args = parser.parse_args()
    reader = keyboard_person if args.by_hand else simulated_person("circle", (12.0, 17.0, 4.0),
                                                                   args.seed)
    main(reader, seed=args.seed)

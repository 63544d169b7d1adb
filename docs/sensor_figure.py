"""The README's sensor-model figure: predicted against measured readings (docs/).

One in-process mission over a circle seen through a Gaussian footprint of FWHM 2.5 cm, the
ground told the footprint; then the point-sensor ground's posterior on the same readings.  For
each, the posterior predictive mean and sd of every reading
(:func:`ground.science.check.predictive_moments`) and its model check, drawn by
:func:`ground.views.plots.predicted_vs_measured`::

    .venv/bin/python docs/sensor_figure.py [--out docs/predicted-vs-measured.png]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ground.mission.config import MissionConfig
from ground.mission.loop import run_mission, step_rng
from ground.mission.sources import SceneSource, simulated_scene
from ground.science import nested
from ground.science.check import check_model, predictive_moments
from ground.science.inquiry import parameter_tolerances, posterior_stats, top_weight_points
from ground.science.models import Data, Levels
from ground.science.sensor import SensorModel
from ground.views.plots import predicted_vs_measured

FWHM = 2.5
SEED = 4
TRUTH = (9.0, 16.0, 5.0)


def fit(config: MissionConfig, data: Data, seed: int) -> tuple[np.ndarray, np.ndarray, dict]:
    """Posterior predictive mean and sd of the readings, and the model check, under the
    mission config's model."""
    model = config.make_model()
    res = nested.run_nested(model, data, n_live=config.n_live, rng=step_rng(seed, len(data), 0))
    theta, w = top_weight_points(res.theta, res.log_w, 4000)
    st = posterior_stats(model, theta, w)
    tol = parameter_tolerances(model, st.mean, config.tolerance_cm)
    check = check_model(model, data, theta, w, stats=st, tolerances=tol, final=True,
                        rng=step_rng(seed, len(data), 6), n_live=config.n_live)
    mean, sd = predictive_moments(model, data, theta, w)
    return mean, sd, check.to_dict()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path(__file__).with_name(
        "predicted-vs-measured.png"))
    out = p.parse_args().out
    levels = Levels()
    scene = simulated_scene("circle", TRUTH, levels, psf_fwhm=FWHM)
    told = MissionConfig(seed=SEED, compare_models=("circle",),
                         sensor=SensorModel.from_levels(levels, psf_fwhm=FWHM))
    res = run_mission(told, SceneSource(scene, seed=SEED))
    pts = np.array([m.point for m in res.measurements])
    data = Data(pts[:, 0], pts[:, 1], np.array([m.value for m in res.measurements]))
    point = MissionConfig(seed=SEED, compare_models=("circle",))
    fits = []
    checks = []
    for label, cfg in ((f"ground told the footprint (FWHM {FWHM:g} cm)", told),
                       ("point-sensor ground, same readings", point)):
        mean, sd, check = fit(cfg, data, SEED)
        fits.append((label, mean, sd))
        checks.append(check)
    predicted_vs_measured(
        data.value, fits, out, checks=checks,
        title=f"{res.n_measurements} readings of circle {TRUTH} cm through a footprint "
              f"({res.stop_reason})")
    print(f"saved {out}: {res.n_measurements} readings, stop {res.stop_reason}; p-values "
          + ", ".join(f"{c['p_value']:.2g}" for c in checks))


if __name__ == "__main__":
    main()

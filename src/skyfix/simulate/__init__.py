"""The simulator: synthetic multi-site fish-eye surveys with ground truth.

>>> from skyfix.simulate import load_scenario, simulate, read_truth
>>> res = simulate(load_scenario("tiny"), "out/tiny", seed=0)      # doctest: +SKIP
>>> truth = read_truth(res.truth_dir)                               # doctest: +SKIP

See ``docs/simulate.md`` for the scenario format and the truth layout.
"""

from skyfix.simulate.scenario import (AircraftSpec, Scenario, SiteSpec, builtin_scenarios,
                                      load_scenario, scenario_from_dict)
from skyfix.simulate.core import SimulationResult, Truth, read_truth, simulate

__all__ = ["Scenario", "SiteSpec", "AircraftSpec", "load_scenario", "scenario_from_dict",
           "builtin_scenarios", "simulate", "SimulationResult", "read_truth", "Truth",
           "export_crops"]


def export_crops(out_dir, n_per_class: int = 1000, seed: int = 0, size_px=None, **kwargs) -> int:
    """Labelled bounding-box crops for classifier training; returns the number written.

    Writes ``out_dir/aircraft/*.png``, ``out_dir/other/*.png`` and ``out_dir/labels.csv``
    (see :mod:`skyfix.simulate.crops`; ``kwargs``: margin, min_crop_px, progress).
    """
    from skyfix.simulate.crops import export_crops as _export

    return _export(out_dir, n_per_class=n_per_class, seed=seed, size_px=size_px, **kwargs)

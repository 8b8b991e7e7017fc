"""End-to-end robustness: survey mistakes a real user brings (see BENCHMARKS.md, locate,
"Robustness sweep")."""

from __future__ import annotations

import shutil

import pytest

from skyfix.cli import main


@pytest.mark.slow
def test_a_site_without_videos_runs_with_sites_and_evaluates(tmp_path, capsys):
    """One camera of three recorded nothing: the error names the key and the way out
    (--sites); locate and evaluate locate then run on the other two."""
    from skyfix.pipeline import evaluate_locate
    from skyfix.simulate import load_scenario, simulate

    sim = simulate(load_scenario("tiny"), tmp_path / "survey", seed=0, workers=1)
    root = sim.survey_path.parent
    (root / "C").mkdir()
    shutil.copy(root / "B" / "camera.toml", root / "C" / "camera.toml")
    with open(sim.survey_path, "a", encoding="utf-8") as fh:
        fh.write('\n[[sites]]\nname = "C"\nlat_deg = 35.4667\nlon_deg = 139.4497\n'
                 'alt_m = 101.5\ncamera = "C/camera.toml"\nvideos = ["C/seg-*.mp4"]\n')
    out = tmp_path / "run"
    rc = main(["locate", str(sim.survey_path), "-o", str(out), "--quiet", "--workers", "1"])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err
    assert "sites[2].videos" in err and "--sites" in err
    rc = main(["locate", str(sim.survey_path), "-o", str(out), "--quiet", "--workers", "1",
               "--sites", "A", "B"])
    assert rc == 0
    # the evaluation reads only the run's sites (it used to fail on C's missing videos)
    res = evaluate_locate(out, sim.truth_dir)
    assert res.trajectory.track_id.nunique() == 1
    assert res.errors.iloc[-1].rms_3d_m < 3.0
    assert set(res.clock.site) == {"A", "B"}

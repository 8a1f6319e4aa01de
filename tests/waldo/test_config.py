import json

import pytest
import yaml

from waldo.config import config_from_dict, config_to_dict, load_config, preset
from waldo.errors import WaldoError


def test_presets_switch_off_the_extensions_for_sam6d():
    w, s = preset("waldo"), preset("sam6d")
    assert (w.pipeline.sampling, w.pipeline.hypotheses, w.matcher.token_layout) == ("dynamic", 3, "separate")
    # the dynamic draw: visibility-weighted farthest points from the winning pass's tokens (sam6d: uniform)
    assert (w.pipeline.sampling_method, w.pipeline.visibility_power, w.pipeline.visibility_pass) == ("fps", 1.0, "best")
    assert s.pipeline.pooled_hypotheses == w.pipeline.pooled_hypotheses == 0  # K of the pooled 2K go on
    # the same weighted SVD in both
    svd = ("svd_weights", "svd_correspondence", "svd_trim_iters", "inlier_threshold")
    assert [getattr(w.pipeline, f) for f in svd] == [getattr(s.pipeline, f) for f in svd]
    # both keep the refinement guard (a hypothesis the dense pass fits worse keeps its coarse pose)
    assert (w.pipeline.pose_ranking, w.pipeline.refine_guard) == (s.pipeline.pose_ranking, s.pipeline.refine_guard) == ("fit", True)
    assert w.pipeline.prior_registration == s.pipeline.prior_registration
    # and the same candidates: a prior-free second coarse pass pooled, poses compared with the depth check
    assert (w.pipeline.prior_free_pass, w.pipeline.fit_score) == (s.pipeline.prior_free_pass, s.pipeline.fit_score) == (True, "eq3_depth")
    assert (s.pipeline.sampling, s.pipeline.hypotheses, s.pipeline.refine_steps, s.matcher.token_layout) == (
        "uniform", 1, 1, "shared")
    assert w.matcher.coarse_points == s.matcher.coarse_points == 196
    # the same registration prior (and its kernel) in both: they differ only in WALDO's extensions
    assert w.matcher.prior_kernel and s.matcher.prior_kernel and w.pipeline.prior_runs == s.pipeline.prior_runs
    # the same hypothesis budget: it is not one of WALDO's extensions
    budget = ("hypothesis_samples", "hypothesis_keep", "hypothesis_score_power", "hypothesis_min_sep_deg")
    assert [getattr(w.pipeline, f) for f in budget] == [getattr(s.pipeline, f) for f in budget]


def test_yaml_and_json_round_trip(tmp_path):
    cfg = preset("waldo").replace(**{"pipeline.hypotheses": 4, "matcher.sa_radii": (0.1, 0.3)})
    (tmp_path / "c.yaml").write_text(yaml.safe_dump(config_to_dict(cfg)))
    (tmp_path / "c.json").write_text(json.dumps(config_to_dict(cfg)))
    assert load_config(tmp_path / "c.yaml") == cfg == load_config(tmp_path / "c.json")
    assert load_config("sam6d") == preset("sam6d")


def test_bad_configs_name_the_problem(tmp_path):
    with pytest.raises(WaldoError, match="unknown preset"):
        preset("waldo2")
    with pytest.raises(WaldoError, match="hypothesis"):
        config_from_dict({"pipeline": {"hypothesis": 3}})
    with pytest.raises(WaldoError, match="sampling"):
        config_from_dict({"pipeline": {"sampling": "random"}})
    with pytest.raises(WaldoError, match="does not exist"):
        load_config(tmp_path / "missing.yaml")
    with pytest.raises(WaldoError, match="prior_normals"):
        preset("waldo").replace(**{"pipeline.prior_normals": "smooth"})
    with pytest.raises(WaldoError, match="prior_normal_radius"):
        preset("waldo").replace(**{"pipeline.prior_normal_radius": 0.0})


@pytest.mark.parametrize("key, value", [("hypotheses", -3), ("hypotheses", 0), ("refine_steps", 0), ("hypotheses", 2.5)])
def test_counts_are_checked_before_what_derives_from_them(key, value):
    # hypotheses=-3 used to be reported as pooled_hypotheses=0 outside [0, 2K=-6], a key never set
    with pytest.raises(WaldoError, match=rf"pipeline\.{key}={value!r}; expected an integer >= 1") as info:
        config_from_dict({"pipeline": {key: value}})
    assert "pooled_hypotheses" not in str(info.value)


def test_the_priors_early_stop_is_a_score_in_0_1_and_off_in_sam6d():
    assert preset("sam6d").pipeline.prior_stop_above == 1.0  # 1.0: every run is made
    assert preset("waldo").replace(**{"pipeline.prior_stop_above": 0.7}).pipeline.prior_stop_above == 0.7
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(WaldoError, match="prior_stop_above"):
            preset("waldo").replace(**{"pipeline.prior_stop_above": bad})

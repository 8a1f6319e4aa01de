"""``tasks.grasping.planners``: one interface for pose-based and model-free planners, and the checks of a plug-in's output."""

import sys
import types

import numpy as np
import pytest

from tasks.grasping.candidates import Grasp
from tasks.grasping.planners import GraspRequest, PosePlanner, load_planner, plan_result_problem, run_planner
from tasks.plugins import PluginError

DOWN = np.diag([1.0, -1.0, -1.0])  # some proper rotation
GOOD = Grasp(R_cam_grasp=DOWN, t_cam_grasp_mm=np.array([10.0, 20.0, 600.0]), opening_mm=60.0, width_mm=44.0, score=0.8)


def _request(**kw):
    return GraspRequest(rgb=np.zeros((8, 8, 3), np.uint8), depth_m=np.full((8, 8), 0.6, np.float32), K=np.eye(3),
                        T_world_cam_mm=np.eye(4), table_z_mm=0.0, **kw)


class Returns:
    """A planner that returns what it was given, whatever it is."""

    def __init__(self, result):
        self.result, self.name = result, "pkg.mod:Returns"

    def plan(self, request):
        return self.result


def _grasp(**changes):
    fields = {"R_cam_grasp": DOWN, "t_cam_grasp_mm": np.array([10.0, 20.0, 600.0]), "opening_mm": 60.0,
              "width_mm": 44.0, "score": 0.5, **changes}
    return Grasp(**fields)


@pytest.mark.parametrize(
    ("result", "status", "words"),
    [
        ([], "no_grasp", "returned no grasp"),
        (None, "invalid_grasp", "returned NoneType"),
        (GOOD, "invalid_grasp", "not a list"),
        ({"R": DOWN}, "invalid_grasp", "returned dict"),
        ([GOOD, "t"], "invalid_grasp", "str (item 1 of its list)"),
        ([_grasp(t_cam_grasp_mm=np.array([np.nan, 0.0, 600.0]))], "invalid_grasp", "NaN"),
        ([_grasp(t_cam_grasp_mm=np.array([0.01, 0.02, 0.6]))], "invalid_grasp", "looks like metres"),
        ([_grasp(opening_mm=0.06)], "invalid_grasp", "looks like metres"),
        ([_grasp(opening_mm=120.0)], "invalid_grasp", "opens 0..85 mm"),
        ([_grasp(R_cam_grasp=2 * DOWN)], "invalid_grasp", "not a rotation"),
        ([_grasp(R_cam_grasp=np.eye(2))], "invalid_grasp", "shape"),
    ],
)
def test_garbage_from_a_planner_is_a_miss_with_its_reason(result, status, words):
    outcome = run_planner(Returns(result), _request())
    assert outcome.status == status and outcome.grasps == () and outcome.best is None
    assert words in outcome.reason
    if status == "invalid_grasp":
        assert "'pkg.mod:Returns'" in outcome.reason  # names the planner


def test_a_good_plan_passes_and_a_raising_planner_is_a_miss():
    assert plan_result_problem([GOOD], Returns(None)) is None
    outcome = run_planner(Returns([GOOD, GOOD]), _request())
    assert outcome.status == "ok" and outcome.best is GOOD and len(outcome.grasps) == 2

    class Raises:
        def plan(self, request):
            raise ZeroDivisionError("bug in a user's planner")

    outcome = run_planner(Raises(), _request())
    assert outcome.status == "planner_error" and "ZeroDivisionError: bug in a user's planner" in outcome.reason


def test_the_pose_planner_needs_a_pose_and_says_so():
    planner = PosePlanner()
    outcome = run_planner(planner, _request())
    assert outcome.status == "no_grasp" and "needs a pose and an object model" in outcome.reason


def test_built_ins_and_plug_ins_load_by_name(monkeypatch):
    from tasks.grasping.antipodal import AntipodalPlanner

    assert isinstance(load_planner("pose"), PosePlanner) and isinstance(load_planner(None), PosePlanner)
    assert isinstance(load_planner("antipodal"), AntipodalPlanner)
    module = types.ModuleType("user_planners")
    module.Mine = type("Mine", (), {"plan": lambda self, request: [GOOD]})
    module.as_function = lambda request: [GOOD]
    module.legacy = lambda pose, asset, T_world_cam_mm, table_z_mm: GOOD
    module.constant = 3
    monkeypatch.setitem(sys.modules, "user_planners", module)
    for spec in ("user_planners:Mine", "user_planners:as_function"):
        assert run_planner(load_planner(spec), _request()).best is GOOD
    legacy = load_planner("user_planners:legacy")
    assert run_planner(legacy, _request()).status == "no_grasp"  # no pose in the request
    assert run_planner(legacy, _request(pose=types.SimpleNamespace(), object_model=object())).best is GOOD
    with pytest.raises(PluginError, match="expected an object with plan"):
        load_planner("user_planners:constant")
    with pytest.raises(PluginError, match="pose"):
        load_planner("nonsense")


def test_the_worked_example_plans_top_down_only():
    from examples.my_planner import TopDownAntipodal

    planner = load_planner("examples.my_planner:TopDownAntipodal")
    assert isinstance(planner, TopDownAntipodal)
    assert run_planner(planner, _request()).status == "no_grasp"  # a flat depth image 60 cm away: no object


def test_the_request_checks_its_arrays():
    from tasks.errors import TasksError

    with pytest.raises(TasksError, match="target_mask"):
        _request(target_mask=np.zeros((4, 4), bool))


def test_the_pose_planner_by_name_plans_as_the_sweeps_default():
    import trimesh

    from tasks.grasping.candidates import grasp_from_pose

    box = trimesh.creation.box(extents=[40.0, 50.0, 90.0])
    # camera 600 mm above a table at z = 0, looking straight down; the box stands under it
    T_world_cam = np.array([[1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, -1.0, 600.0], [0, 0, 0, 1]])
    pose = types.SimpleNamespace(R_cam_obj=np.diag([1.0, -1.0, -1.0]), t_cam_obj_mm=np.array([0.0, 0.0, 555.0]))
    request = GraspRequest(rgb=np.zeros((8, 8, 3), np.uint8), depth_m=np.full((8, 8), 0.6, np.float32), K=np.eye(3),
                           T_world_cam_mm=T_world_cam, table_z_mm=0.0, target_mask=np.ones((8, 8), bool),
                           pose=pose, object_model=box)
    (planned,) = run_planner(load_planner("pose"), request).grasps
    expected = grasp_from_pose(pose, box, T_world_cam, 0.0)
    np.testing.assert_array_equal(planned.t_cam_grasp_mm, expected.t_cam_grasp_mm)
    np.testing.assert_array_equal(planned.R_cam_grasp, expected.R_cam_grasp)

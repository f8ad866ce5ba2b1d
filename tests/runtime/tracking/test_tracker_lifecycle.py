"""Tracker lifecycle on a scripted fake backend (fake_graphs.py): exact ids, emissions and world positions."""


import numpy as np
import pytest

from runtime.core import geometry as g
from runtime.core.errors import InputError
from runtime.evaluation.submission import MAX_BOXES_PER_FRAME
from runtime.tracking.thresholds import TrackerThresholds
from runtime.tracking.tracker import Tracker

import fake_graphs as fake  # noqa: E402

CAR = fake.ScriptedObject(position=(15.0, 4.0, 0.8), velocity=(3.0, 0.5), yaw=0.2)


def run(graphs, tracker=None, recorder=None):
    tracker = tracker or Tracker(graphs, TrackerThresholds(), recorder=recorder)
    return [tracker.step(*graphs.step_inputs(f), sample_token=f"tok{f}") for f in range(graphs.frames)]


def ids(emitted):
    return [[b["tracking_id"] for b in frame] for frame in emitted]


def visible_except(hidden, frames, score=0.9):
    return [{} if f in hidden else {0: score} for f in range(frames)]


def test_one_object_at_constant_velocity_keeps_one_id_in_world_frame():
    graphs = fake.ScriptedGraphs([CAR], [{0: 0.9}] * 20)
    emitted = run(graphs)
    assert ids(emitted) == [["0"]] * 20
    for f, (box,) in enumerate(emitted):
        assert box["sample_token"] == f"tok{f}"
        np.testing.assert_allclose(box["translation"], CAR.world_at(graphs.time_s(f)), atol=1e-4)
        np.testing.assert_allclose(box["velocity"], CAR.velocity, atol=1e-5)
        np.testing.assert_allclose(box["size"], CAR.size, rtol=1e-5)
        np.testing.assert_allclose(box["rotation"], g.yaw_to_quat(CAR.yaw), atol=1e-5)
        assert box["tracking_name"] == "car"
        assert box["tracking_score"] == pytest.approx(0.9, abs=1e-6)
    assert set(emitted[0][0]) == {"sample_token", "translation", "size", "rotation", "velocity",
                                  "tracking_id", "tracking_name", "tracking_score"}


def test_predicted_reference_point_lands_on_the_object_in_the_new_ego_frame():
    # constant velocity + ego motion: the geometric prediction (paper Eq. 3) is exact
    graphs = fake.ScriptedGraphs([CAR], [{0: 0.9}] * 10)
    run(graphs)
    for f, objs, ref in graphs.track_inputs[1:]:
        assert objs.tolist() == [0]
        centre, _, _ = graphs.object_in_ego(0, f)
        np.testing.assert_allclose(g.denormalize_points(ref[0], graphs.config["pc_range"]), centre, atol=1e-4)


@pytest.mark.parametrize("hidden_frames", [1, 3, 4])
def test_object_hidden_briefly_keeps_its_id(hidden_frames):
    hidden = set(range(5, 5 + hidden_frames))
    emitted = run(fake.ScriptedGraphs([CAR], visible_except(hidden, 15)))
    assert ids(emitted) == [[] if f in hidden else ["0"] for f in range(15)]


@pytest.mark.parametrize("hidden_frames", [5, 6])
def test_object_hidden_for_max_misses_comes_back_with_a_new_id(hidden_frames):
    hidden = set(range(5, 5 + hidden_frames))
    emitted = run(fake.ScriptedGraphs([CAR], visible_except(hidden, 15)))
    assert ids(emitted) == [[] if f in hidden else ["0"] if f < 5 else ["1"] for f in range(15)]


def test_score_between_keep_and_birth_is_emitted_but_neither_misses_nor_resets():
    scores = [0.9, 0.3, 0.3, 0.3, 0.3, 0.37, 0.37, 0.3, 0.9]  # 4 misses, 2 neutral frames, the 5th miss
    emitted = run(fake.ScriptedGraphs([CAR], [{0: s} for s in scores]))
    assert ids(emitted) == [["0"], [], [], [], [], ["0"], ["0"], [], ["1"]]
    scores = [0.9, 0.3, 0.3, 0.3, 0.3, 0.45, 0.3, 0.3, 0.3, 0.3, 0.9]  # 0.45 >= birth resets the misses
    emitted = run(fake.ScriptedGraphs([CAR], [{0: s} for s in scores]))
    assert ids(emitted) == [["0"], [], [], [], [], ["0"], [], [], [], [], ["0"]]


def test_fresh_query_below_birth_is_not_born():
    emitted = run(fake.ScriptedGraphs([CAR], [{0: 0.39}] * 5))
    assert ids(emitted) == [[]] * 5


def test_two_crossing_objects_keep_their_ids():
    north = fake.ScriptedObject(position=(20.0, -10.0, 0.5), velocity=(0.0, 2.0), yaw=np.pi / 2)
    south = fake.ScriptedObject(position=(20.0, 10.0, 0.5), velocity=(0.0, -2.0), yaw=-np.pi / 2, label=6)
    graphs = fake.ScriptedGraphs([north, south], [{0: 0.8, 1: 0.9}] * 20)
    emitted = run(graphs)
    for f, frame in enumerate(emitted):
        by_id = {b["tracking_id"]: b for b in frame}
        assert sorted(by_id) == ["0", "1"]
        np.testing.assert_allclose(by_id["0"]["translation"], north.world_at(graphs.time_s(f)), atol=1e-4)
        np.testing.assert_allclose(by_id["1"]["translation"], south.world_at(graphs.time_s(f)), atol=1e-4)
        assert (by_id["0"]["tracking_name"], by_id["1"]["tracking_name"]) == ("car", "pedestrian")
        assert [b["tracking_id"] for b in frame] == ["1", "0"]  # highest score first
    assert graphs.time_s(9) < 5.0 < graphs.time_s(10)  # their paths cross at t = 5 s, mid-scene


def test_empty_scene_gives_empty_lists_and_no_motion_model_calls():
    calls = []
    emitted = run(fake.ScriptedGraphs([], [{}] * 6), recorder=lambda name, i, o: calls.append(name))
    assert emitted == [[]] * 6
    assert calls == ["backbone", "decoder"] * 6


def test_lmm_runs_object_motion_then_ego_motion():
    calls = []
    graphs = fake.ScriptedGraphs([CAR], [{0: 0.9}] * 4)
    run(graphs, recorder=lambda name, inputs, outputs: calls.append((name, inputs, outputs)))
    assert [c[0] for c in calls] == ["backbone", "decoder"] + ["lmm", "lmm", "track_embedding",
                                                               "backbone", "decoder"] * 3
    for f in (1, 2, 3):
        first, second, embed = calls[2 + 5 * (f - 1): 5 + 5 * (f - 1)]
        dt = graphs.time_s(f) - graphs.time_s(f - 1)
        _, _, velocity = graphs.object_in_ego(0, f - 1)  # decoded in the previous ego frame
        np.testing.assert_allclose(first[1]["transform"], [[1, 0, 0, 0, 1, 0, *(velocity * dt), 0]], atol=1e-6)
        ego = g.rigid_to_9d(g.ego_motion(graphs.ego_poses[f - 1], graphs.ego_poses[f]))
        np.testing.assert_allclose(second[1]["transform"], [ego], atol=1e-6)
        np.testing.assert_array_equal(second[1]["query"], first[2]["moved_query"])  # chained, not parallel
        np.testing.assert_array_equal(embed[1]["query"], second[2]["moved_query"])


def test_id_counter_belongs_to_the_tracker_instance():
    graphs = fake.ScriptedGraphs([CAR], visible_except(set(range(3, 9)), 12))
    first = run(graphs)
    assert ids(first)[-1] == ["1"]
    assert ids(run(graphs)) == ids(first)  # a fresh Tracker starts at 0 again
    other = Tracker(graphs)
    assert other.step(*graphs.step_inputs(0))[0]["tracking_id"] == "0"


def test_at_most_500_boxes_a_frame_highest_scores_first():
    n = 600
    objects = [fake.ScriptedObject(position=(-45.0 + 3 * (i % 30), -40.0 + 4 * (i // 30), 0.0), velocity=(0.0, 0.0),
                                   label=i % 7) for i in range(n)]
    scores = {i: 0.45 + 0.5 * i / n for i in range(n)}
    graphs = fake.ScriptedGraphs(objects, [scores, scores], num_queries=n + 8)
    tracker = Tracker(graphs)
    for f in range(2):
        emitted = tracker.step(*graphs.step_inputs(f))
        assert len(emitted) == MAX_BOXES_PER_FRAME
        assert len(tracker.tracks) == n
        assert [b["tracking_id"] for b in emitted] == [str(i) for i in range(n - 1, n - 1 - MAX_BOXES_PER_FRAME, -1)]


def test_track_table_arrays_stay_equal_length():
    graphs = fake.ScriptedGraphs([CAR, CAR], [{0: 0.9, 1: 0.9}, {0: 0.9}, {0: 0.9}] + [{}] * 5)
    tracker = Tracker(graphs)
    for f in range(graphs.frames):
        tracker.step(*graphs.step_inputs(f))
        t = tracker.tracks
        lengths = {len(t.query), len(t.ref), len(t.box), len(t.score), len(t.label), len(t.id), len(t.misses)}
        assert lengths == {len(t)}
    assert len(tracker.tracks) == 0  # both missed 5 frames in a row by the end (object 1 from frame 1)


def test_thresholds_round_trip_and_validation():
    th = TrackerThresholds()
    assert th.to_dict() == {"birth": 0.4, "keep": 0.35, "max_misses": 5, "max_tracks": 1000, "nms_radius": 0.0,
                            "score_range_scale": 0.0}
    assert TrackerThresholds.from_dict(th.to_dict()) == th
    assert TrackerThresholds.from_dict({"keep": 0.2}) == TrackerThresholds(keep=0.2)
    assert TrackerThresholds.from_dict({"max_tracks": 7}) == TrackerThresholds(max_tracks=7)
    assert TrackerThresholds.from_dict({"nms_radius": 2}) == TrackerThresholds(nms_radius=2.0)
    for bad, field in [({"birth": 1.5}, "thresholds.birth"), ({"keep": "x"}, "thresholds.keep"),
                       ({"max_misses": 0}, "thresholds.max_misses"), ({"max_misses": 2.0}, "thresholds.max_misses"),
                       ({"other": 1}, "thresholds.other"), ({"max_tracks": 0}, "thresholds.max_tracks"),
                       ({"max_tracks": 100_001}, "thresholds.max_tracks"), ({"max_tracks": 5.0}, "thresholds.max_tracks"),
                       ({"max_tracks": True}, "thresholds.max_tracks"), ({"birth": float("nan")}, "thresholds.birth"),
                       ({"nms_radius": -1.0}, "thresholds.nms_radius"),
                       ({"nms_radius": 101.0}, "thresholds.nms_radius"),
                       ({"nms_radius": float("nan")}, "thresholds.nms_radius"),
                       ({"nms_radius": True}, "thresholds.nms_radius"),
                       ({"score_range_scale": -1.0}, "thresholds.score_range_scale"),
                       ({"score_range_scale": 10_001.0}, "thresholds.score_range_scale"),
                       ({"score_range_scale": float("inf")}, "thresholds.score_range_scale"),
                       ({"score_range_scale": "80"}, "thresholds.score_range_scale")]:
        with pytest.raises(InputError) as e:
            TrackerThresholds.from_dict(bad)
        assert e.value.field == field


def test_score_range_scale_decays_the_written_score_with_range_and_changes_no_decision():
    """A car 15-25 m out at score 0.9 and a parked one 49 m out at 0.4 (birth): with a scale of 10 m the far one
    is written at about 0.4 x e^-4.9 = 0.003, far below keep, yet both keep their ids and positions on every
    frame."""
    far = fake.ScriptedObject(position=(-45.0, 20.0, 0.5), velocity=(0.0, 0.0), yaw=1.0)
    script = [{0: 0.9, 1: 0.4}] * 8
    plain_graphs = fake.ScriptedGraphs([CAR, far], script)
    plain = run(plain_graphs)
    graphs = fake.ScriptedGraphs([CAR, far], script)
    decayed = run(graphs, Tracker(graphs, TrackerThresholds(score_range_scale=10.0)))
    assert ids(decayed) == ids(plain) == [["0", "1"]] * 8
    for f, (boxes, plain_boxes) in enumerate(zip(decayed, plain)):
        for obj, (box, plain_box) in enumerate(zip(boxes, plain_boxes)):
            assert box["translation"] == plain_box["translation"]
            centre, _, _ = graphs.object_in_ego(obj, f)
            expected = (0.9, 0.4)[obj] * np.exp(-np.hypot(centre[0], centre[1]) / 10.0)
            assert box["tracking_score"] == pytest.approx(expected, rel=1e-5)
    assert decayed[0][1]["tracking_score"] < 0.01 < 0.35  # below keep, still written: no decision uses it


CAP_WARNING = "warning: more than 5 tracks (thresholds.max_tracks); the lowest-scoring ones are dropped\n"


def test_over_max_tracks_the_lowest_scores_are_dropped_and_said_once(capsys):
    # eight parked cars, scores rising with the index: cars 3..7 score highest and are born as ids 0..4
    objects = [fake.ScriptedObject(position=(10.0 + 4 * i, -6.0, 0.5), velocity=(0.0, 0.0)) for i in range(8)]
    scores = {i: 0.5 + 0.05 * i for i in range(8)}
    graphs = fake.ScriptedGraphs(objects, [scores] * 3)
    tracker = Tracker(graphs, TrackerThresholds(max_tracks=5))
    for f in range(3):
        emitted = tracker.step(*graphs.step_inputs(f))
        # from frame 1 on, cars 0..2 are fresh detections again (no track holds them) and lose to the five
        assert tracker.tracks.id.tolist() == [0, 1, 2, 3, 4]
        assert [b["tracking_id"] for b in emitted] == ["4", "3", "2", "1", "0"]
        np.testing.assert_allclose([b["tracking_score"] for b in emitted], [0.85, 0.8, 0.75, 0.7, 0.65], atol=1e-6)
    assert tracker.next_id == 5  # a birth that is dropped at once takes no id
    assert capsys.readouterr().err == CAP_WARNING  # once per Tracker, not once per frame


def test_with_keep_0_the_table_stops_growing_at_max_tracks(capsys):
    # One new car a frame, seen once and then hidden: with keep 0 no track ever misses, so without a cap the
    # table would hold every car ever seen. The newest (0.9) outranks the hidden ones (0.1); among those equal
    # scores the older tracks stay.
    objects = [fake.ScriptedObject(position=(10.0 + 3 * i, 5.0, 0.5), velocity=(0.0, 0.0)) for i in range(9)]
    graphs = fake.ScriptedGraphs(objects, [{f: 0.9} for f in range(9)])
    tracker = Tracker(graphs, TrackerThresholds(keep=0.0, max_tracks=5))
    tables = []
    for f in range(9):
        tracker.step(*graphs.step_inputs(f))
        tables.append(tracker.tracks.id.tolist())
    assert tables == [[0], [0, 1], [0, 1, 2], [0, 1, 2, 3], [0, 1, 2, 3, 4],
                      [0, 1, 2, 3, 5], [0, 1, 2, 3, 6], [0, 1, 2, 3, 7], [0, 1, 2, 3, 8]]
    assert capsys.readouterr().err == CAP_WARNING
    assert Tracker(graphs, TrackerThresholds()).thresholds.max_tracks == 1000  # the default


# Duplicate suppression (thresholds.nms_radius): two same-class detections 0.6 m apart stand for one object
# seen twice, which an under-trained decoder does; the fake decoder gives each its own detection row.
TWIN = fake.ScriptedObject(position=(15.6, 4.0, 0.8), velocity=(3.0, 0.5), yaw=0.2)


def test_without_nms_a_duplicate_detection_is_a_second_track():
    emitted = run(fake.ScriptedGraphs([CAR, TWIN], [{0: 0.9, 1: 0.8}] * 6))
    assert ids(emitted) == [["0", "1"]] * 6


def test_nms_radius_keeps_the_duplicate_from_being_born_every_frame():
    graphs = fake.ScriptedGraphs([CAR, TWIN], [{0: 0.9, 1: 0.8}] * 6)
    tracker = Tracker(graphs, TrackerThresholds(nms_radius=1.0))
    assert ids(run(graphs, tracker)) == [["0"]] * 6
    assert tracker.next_id == 1
    # beyond the radius both are objects: 0.6 m apart, radius 0.5
    graphs = fake.ScriptedGraphs([CAR, TWIN], [{0: 0.9, 1: 0.8}] * 6)
    assert ids(run(graphs, Tracker(graphs, TrackerThresholds(nms_radius=0.5)))) == [["0", "1"]] * 6


def test_nms_keeps_the_higher_score_and_is_per_class():
    graphs = fake.ScriptedGraphs([CAR, TWIN], [{0: 0.7, 1: 0.95}] * 3)
    emitted = run(graphs, Tracker(graphs, TrackerThresholds(nms_radius=1.0)))
    assert ids(emitted) == [["0"]] * 3
    np.testing.assert_allclose(emitted[0][0]["translation"], TWIN.world_at(0.0), atol=1e-4)
    walker = fake.ScriptedObject(position=TWIN.position, velocity=TWIN.velocity, label=6)  # a pedestrian
    graphs = fake.ScriptedGraphs([CAR, walker], [{0: 0.9, 1: 0.8}] * 3)
    emitted = run(graphs, Tracker(graphs, TrackerThresholds(nms_radius=1.0)))
    assert ids(emitted) == [["0", "1"]] * 3
    assert [b["tracking_name"] for b in emitted[0]] == ["car", "pedestrian"]


def test_a_track_that_runs_into_another_is_hidden_counts_misses_and_is_removed():
    # The second car starts 3.1 m behind and closes at 0.5 m/s (0.25 m a frame): from frame 9 to 16 it is within
    # 1 m of the first car's track (which scores higher), so it is hidden and misses; at its 5th miss (frame 13)
    # it is removed, and its fresh detections are not born. At frame 17 it is 1.15 m ahead: born with a new id.
    ahead = fake.ScriptedObject(position=(11.9, 4.0, 0.8), velocity=(3.5, 0.5), yaw=0.2)
    times = [1_000_000 + 500_000 * f for f in range(20)]
    graphs = fake.ScriptedGraphs([CAR, ahead], [{0: 0.9, 1: 0.8}] * 20, timestamps_us=times)
    tracker = Tracker(graphs, TrackerThresholds(nms_radius=1.0))
    emitted, tables = [], []
    for f in range(graphs.frames):
        emitted.append(tracker.step(*graphs.step_inputs(f)))
        tables.append(tracker.tracks.id.tolist())
    gap = [float(np.linalg.norm(CAR.world_at(0.5 * f)[:2] - ahead.world_at(0.5 * f)[:2])) for f in range(20)]
    assert [f for f in range(20) if gap[f] < 1.0] == list(range(9, 17))  # the scenario is what the comment says
    assert ids(emitted) == [["0", "1"]] * 9 + [["0"]] * 8 + [["0", "2"]] * 3
    assert tables == [[0, 1]] * 13 + [[0]] * 4 + [[0, 2]] * 3
    assert tracker.tracks.misses.tolist() == [0, 0]

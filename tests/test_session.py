"""Maps that last: drives that come back through one simulated scene (start, direction, noise
seed, origin.txt), the saved session (round trip, refusals) and relocalisation of a new drive in
it (a fix on a revisiting drive, none in another scene)."""

from __future__ import annotations

import numpy as np
import pytest

from caelo_graph import se3
from caelo_graph.errors import ConfigError
from caelo_graph.sim.synthetic import SyntheticSequence


def _scene_key(seq: SyntheticSequence) -> bytes:
    """Bytes of every object of the scene, in order."""
    parts = []
    for name, value in sorted(vars(seq.scene).items()):
        if isinstance(value, np.ndarray):
            parts.append(name.encode() + value.tobytes())
    return b"".join(parts)


@pytest.mark.parametrize("route", ["loop", "reverse"])
def test_two_drives_of_one_scene_meet_where_the_start_says(route: str) -> None:
    """Drive B starts 40 m along drive A's route (forward), or there heading the other way: the
    scene is the same object for object; B's origin (its frame 0 in the scene's frame) is the
    road's pose 40 m along A's route, heading the same way or the other; B's frames, put in A's
    frame through the origins, pass within 1.5 m of A's nearest frame."""
    a = SyntheticSequence(frames=120, seed=2, route=route)
    assert _scene_key(a) and np.allclose(a.origin_pose, np.eye(4), atol=1e-12)
    xy, yaw = a.path.at(np.array([40.0]))
    for direction, turn in (("forward", 0.0), ("backward", np.pi)):
        b = SyntheticSequence(frames=8, seed=2, route=route, start_m=40.0, direction=direction)
        assert _scene_key(b) == _scene_key(a)
        o = b.origin_pose
        np.testing.assert_allclose(o[:3, 3], [xy[0, 0], xy[0, 1], 0.0], atol=1e-9)
        heading = np.arctan2(o[1, 0], o[0, 0])
        assert abs((heading - yaw[0] - turn + np.pi) % (2 * np.pi) - np.pi) < 1e-9
        in_a = se3.inverse(a.origin_pose) @ b.origin_pose @ b.gt_poses
        gap = np.linalg.norm(in_a[:, None, :3, 3] - a.gt_poses[None, :, :3, 3], axis=2).min(axis=1)
        assert gap.max() < 1.5, gap
        assert np.allclose(b.gt_poses[0], np.eye(4), atol=1e-12)  # B's own frame: frame 0


def test_the_drive_seed_changes_the_noise_only() -> None:
    a = SyntheticSequence(frames=3, seed=1, route="loop")
    b = SyntheticSequence(frames=3, seed=1, route="loop", drive_seed=7)
    same = SyntheticSequence(frames=3, seed=1, route="loop", drive_seed=1)
    assert np.array_equal(a.gt_poses, b.gt_poses) and _scene_key(a) == _scene_key(b)
    assert not np.array_equal(a[2].points, b[2].points)
    assert np.array_equal(a[2].points, same[2].points)


def test_drives_the_scene_cannot_take_are_refused() -> None:
    with pytest.raises(ConfigError, match="route: loop or reverse"):
        SyntheticSequence(frames=3, route="open", start_m=10.0)
    with pytest.raises(ConfigError, match="route: loop or reverse"):
        SyntheticSequence(frames=3, route="open", direction="backward")
    with pytest.raises(ConfigError, match="direction"):
        SyntheticSequence(frames=3, route="loop", direction="sideways")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="start_m"):
        SyntheticSequence(frames=3, route="loop", start_m=-1.0)


def test_synth_writes_the_origin_of_a_drive_that_starts_elsewhere(tmp_path) -> None:
    """origin.txt is frame 0 in the scene's frame, in the camera frame as poses/SS.txt."""
    from caelo_graph.config import load_config
    from caelo_graph.io.kitti_export import KITTI_00_TR, write_kitti_sequence
    from caelo_graph.sim.synthetic import from_config

    syn = load_config(None, ["synthetic.frames=2", "synthetic.route=loop", "synthetic.start_m=25",
                             "synthetic.direction=backward"]).synthetic
    seq = from_config(syn)
    assert seq.start_m == 25.0 and seq.direction == "backward" and seq.drive_seed == seq.seed
    write_kitti_sequence(seq, tmp_path, "05")
    row = np.loadtxt(tmp_path / "sequences" / "05" / "origin.txt").reshape(3, 4)
    want = KITTI_00_TR @ seq.origin_pose @ np.linalg.inv(KITTI_00_TR)
    np.testing.assert_allclose(row, want[:3], rtol=0, atol=1e-9)
    assert np.linalg.norm(seq.origin_pose[:3, 3]) > 5.0  # not the identity: it starts elsewhere

"""The loader's cache hook: any WindowCache object, one or several by role."""

import numpy as np
from libero_fixtures import write_libero_file

from pipeline.cli import main
from pipeline.loader import WindowDataset


class FrameIndexCache:
    """Writes (episode, frame) into the tokens, so the test sees which frames a window got."""

    def __init__(self, offset: float):
        self.offset = offset
        self.calls = []

    def read_window(self, episode_index, frame_index, horizon):
        self.calls.append((episode_index, frame_index, horizon))
        frames = np.arange(frame_index, frame_index + horizon + 1, dtype=np.float32)
        patch = np.broadcast_to(frames[:, None, None] + self.offset, (horizon + 1, 4, 6)).copy()
        return {
            "wm.patch_tokens": patch,
            "wm.register_tokens": patch[:horizon, :1].repeat(17, 1),
            "wm.is_pad": np.zeros(horizon + 1, bool),
        }


def test_single_and_per_role_caches(tmp_path):
    write_libero_file(tmp_path / "src" / "a_demo.hdf5", num_demos=2, lengths=[6, 4])
    assert (
        main(["ingest", "libero", str(tmp_path / "src"), "--out", str(tmp_path / "ds"), "--no-progress"]) == 0
    )
    one = FrameIndexCache(0.0)
    item = WindowDataset(str(tmp_path / "ds"), horizon=3, cache=one)[7]  # episode 1, frame 1
    assert one.calls == [(1, 1, 3)]
    assert item["wm.patch_tokens"].shape == (4, 4, 6) and item["wm.register_tokens"].shape == (3, 17, 6)
    np.testing.assert_array_equal(item["wm.patch_tokens"][:, 0, 0].numpy(), [1, 2, 3, 4])
    both = WindowDataset(
        str(tmp_path / "ds"),
        horizon=2,
        cache={"wrist": FrameIndexCache(0.0), "third_person": FrameIndexCache(100.0)},
    )[2]
    assert "wm.patch_tokens" not in both
    np.testing.assert_array_equal(both["wm.wrist.patch_tokens"][:, 0, 0].numpy(), [2, 3, 4])
    np.testing.assert_array_equal(both["wm.third_person.patch_tokens"][:, 0, 0].numpy(), [102, 103, 104])
    assert both["wm.third_person.is_pad"].shape == (3,)

"""Picture helpers: a missing mask is drawn as "no mask", and the work-area crop follows the robot's tool."""
import numpy as np

from rodyn_ros.viz import crop_upscaled, frame_tile, no_mask_tile, work_area_box


def test_missing_mask_is_not_a_black_tile():
    rgb = np.zeros((64, 64, 3), np.uint8)
    depth = np.ones((64, 64), np.float32)
    tile = frame_tile(rgb, depth, None)[:, 128:]
    assert tile.mean() > 60                      # grey, not black
    assert (tile > 200).any()                    # with text on it
    np.testing.assert_array_equal(tile, no_mask_tile(64, 64))
    empty = frame_tile(rgb, depth, np.zeros((64, 64)))[:, 128:]
    assert empty.max() == 0                      # a real but empty mask stays black


def test_work_area_box_is_around_the_tool_end_of_the_arm():
    m = np.zeros((3, 64, 64))
    m[:, 0:4, 0:30] = 1                          # the arm enters from the top-left border ...
    m[:, 4:50, 26:30] = 1                        # ... and reaches down to its tool at (49, 28)
    y0, x0, y1, x1 = work_area_box(m, 32)
    assert (y1 - y0, x1 - x0) == (32, 32)
    assert y0 <= 49 < y1 and x0 <= 28 < x1
    assert y0 > 16                               # centred on the far end, not on the base
    assert work_area_box(np.zeros((1, 64, 64)), 32) == (16, 16, 48, 48)
    crop = crop_upscaled(np.arange(64 * 64 * 3, dtype=np.uint8).reshape(64, 64, 3), (0, 0, 32, 32), 64)
    assert crop.shape == (64, 64, 3)

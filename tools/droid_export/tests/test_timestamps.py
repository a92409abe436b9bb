"""cam0/data.csv reading and the stream index -> nanosecond mapping."""

from __future__ import annotations

import numpy as np
import pytest

from droid_export.timestamps import (StampError, parse_cam0_csv, read_cam0_stamps,
                                     stream_to_stamps)

from . import euroc_fixture as ef


def test_parse_crlf_header_and_spaces():
    text = "#timestamp [ns],filename\r\n100, 100.png \r\n200,200.png\r\n\r\n"
    assert parse_cam0_csv(text) == [(100, "100.png"), (200, "200.png")]
    assert parse_cam0_csv("#h\n5,a.png\n7,b.png") == [(5, "a.png"), (7, "b.png")]


@pytest.mark.parametrize("text,msg", [
    ("#h\n100,a.png\n100,b.png\n", "data.csv:3.*not after 100"),
    ("#h\n200,a.png\n100,b.png\n", "data.csv:3"),
    ("#h\nabc,a.png\n", "data.csv:2.*not an integer"),
    ("#h\n1,a.png,extra\n", "data.csv:2.*got 3"),
    ("#h\n", "no images"),
])
def test_parse_rejects_with_line(text, msg):
    with pytest.raises(StampError, match=msg):
        parse_cam0_csv(text, "cam0/data.csv")


def test_read_sequence_and_mav0_folder(tmp_path):
    stamps = ef.write_sequence(str(tmp_path), 3)
    rows = read_cam0_stamps(str(tmp_path))
    assert [r[0] for r in rows] == stamps
    assert rows[1][1].endswith(f"mav0/cam0/data/{stamps[1]}.png")
    assert read_cam0_stamps(str(tmp_path / "mav0")) == rows
    with pytest.raises(StampError, match="cannot read"):
        read_cam0_stamps(str(tmp_path / "nope"))


def test_stream_index_maps_to_its_row():
    stamps = [1000 + 10 * i for i in range(10)]
    out = stream_to_stamps(np.array([0, 3, 4, 9], dtype=np.float32), stamps)
    assert out.dtype == np.int64
    np.testing.assert_array_equal(out, [1000, 1030, 1040, 1090])
    # a mapping works as well (e.g. only the rows that were fed)
    np.testing.assert_array_equal(stream_to_stamps([2, 5], {2: 7, 5: 9}), [7, 9])
    # EuRoC-size stamps survive (beyond float64's integer range)
    big = [ef.T0_NS + 1, ef.T0_NS + 3]
    assert stream_to_stamps([0, 1], big).tolist() == big


@pytest.mark.parametrize("tstamp,msg", [
    ([0, 1.5], "keyframe 1.*not an integer"),
    ([0, 12], "keyframe 1.*stream index 12 names no image"),
    ([-1, 2], "keyframe 0.*names no image"),
    ([3, 2], "keyframe 1.*not after"),
    ([0, float("nan")], "keyframe 1"),
])
def test_stream_index_errors(tstamp, msg):
    with pytest.raises(StampError, match=msg):
        stream_to_stamps(tstamp, list(range(10)))

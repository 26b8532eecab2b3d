"""Readers on the real shared data, and every bad-input case the issue names."""

from __future__ import annotations

import json
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hpp.cli import main as hpp_main
from hpp.data.readers import read_scenarionet, read_scenarios
from hpp.data.readers.scenarionet import load_scenarionet_dict
from hpp.data.readers.tfrecord import iter_records, write_records
from hpp.data.scenario import MapKind
from hpp.errors import DataError, RecordFramingError, ScenarioContentError, UnsafePickleError

REPO = Path(__file__).resolve().parents[2]


def test_every_shared_file_matches_the_manifest(shared_data, manifest):
    assert len(manifest) >= 150
    for row in manifest:
        scenarios = list(read_scenarios(shared_data / row["file"]))
        assert len(scenarios) == 1, row["file"]
        s = scenarios[0]
        counts = s.map_feature_counts()
        assert s.scenario_id == row["scenario_id"]
        assert s.dataset == row["dataset"]
        assert s.num_tracks == int(row["n_tracks"]), row["file"]
        assert s.num_steps == int(row["n_steps"]), row["file"]
        assert counts.get("lane", 0) == int(row["n_lanes"]), row["file"]
        assert counts.get("crosswalk", 0) == int(row["n_crosswalks"]), row["file"]
        assert len(s.traffic_lights.lane_ids) == int(row["n_traffic_lights"]), row["file"]
        assert abs(s.dt - float(row["dt"])) < 2e-3, row["file"]
        assert s.states.shape == (s.num_tracks, s.num_steps, 9)
        assert np.isfinite(s.states).all()
        assert 0 <= s.sdc_index < s.num_tracks


def test_native_tfrecords_parse(womd_tfrecords):
    assert len(womd_tfrecords) == 2
    by_id = {s.scenario_id: s for path in womd_tfrecords for s in read_scenarios(path)}
    one = by_id["637f20cafde22ff8"]
    assert (one.num_tracks, one.num_steps, one.current_index) == (83, 91, 10)
    assert one.map_feature_counts()["lane"] == 199
    assert one.traffic_lights.num_observed_steps == 91
    assert len(one.tracks_to_predict) == 3
    lanes = one.features_of_kind(MapKind.LANE)
    assert any(lane.exit_lanes for lane in lanes) and all(lane.points.shape[1] == 3 for lane in lanes)
    # The SDC is a valid vehicle at the current step, moving at a plausible speed.
    sdc = one.states[one.sdc_index, one.current_index]
    assert one.valid[one.sdc_index, one.current_index] and one.object_types[one.sdc_index] == 1
    assert np.hypot(sdc[7], sdc[8]) < 40
    other = by_id["ee519cf571686d19"]
    assert (other.num_tracks, other.traffic_lights.num_observed_steps) == (257, 0)


def _first_record_bytes(path: Path) -> bytes:
    return next(iter_records(path)).data


def test_payload_crc_corruption_names_file_record_and_offset(womd_tfrecords, tmp_path):
    good = _first_record_bytes(womd_tfrecords[0])
    path = tmp_path / "two.tfrecord"
    write_records(path, [good, good])
    raw = bytearray(path.read_bytes())
    second_offset = 12 + len(good) + 4
    raw[second_offset + 12 + 100] ^= 0xFF  # flip a payload byte of record 1
    path.write_bytes(bytes(raw))
    with pytest.raises(RecordFramingError) as info:
        list(read_scenarios(path))
    error = info.value
    assert error.record == 1 and error.offset == second_offset and str(path) in str(error)
    assert "payload CRC" in str(error)


def test_length_crc_corruption(womd_tfrecords, tmp_path):
    path = tmp_path / "bad_len.tfrecord"
    write_records(path, [_first_record_bytes(womd_tfrecords[0])])
    raw = bytearray(path.read_bytes())
    raw[9] ^= 0x01  # length CRC
    path.write_bytes(bytes(raw))
    with pytest.raises(RecordFramingError, match="length CRC") as info:
        list(read_scenarios(path))
    assert info.value.record == 0 and info.value.offset == 0


@pytest.mark.parametrize("cut", [5, 12 + 1000, -2])
def test_truncated_record(womd_tfrecords, tmp_path, cut):
    src = womd_tfrecords[0].read_bytes()
    path = tmp_path / "cut.tfrecord"
    path.write_bytes(src[:cut] if cut > 0 else src[: len(src) + cut])
    with pytest.raises(RecordFramingError, match="truncated") as info:
        list(read_scenarios(path))
    assert info.value.record == 0 and info.value.offset == 0 and str(path) in str(info.value)


def test_non_scenario_bytes(tmp_path):
    path = tmp_path / "junk.tfrecord"
    write_records(path, [b"this is not a protobuf scenario \xff\xfe\x00"])
    with pytest.raises(DataError, match="not a WOMD Scenario") as info:
        list(read_scenarios(path))
    assert info.value.record == 0 and info.value.offset == 0


def test_streaming_reads_one_record_at_a_time(womd_tfrecords, tmp_path):
    good = _first_record_bytes(womd_tfrecords[0])
    path = tmp_path / "many.tfrecord-00000-of-01000"
    write_records(path, [good] * 5)
    stream = read_scenarios(path)
    first = next(stream)  # a generator: nothing past record 0 has been parsed yet
    assert first.scenario_id == "637f20cafde22ff8"
    assert sum(1 for _ in stream) == 4


class _Evil:
    def __reduce__(self):
        return (print, ("pwned",))


def test_pickle_with_foreign_class_is_rejected(tmp_path):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"tracks": {}, "metadata": {}, "x": _Evil()}))
    with pytest.raises(UnsafePickleError, match="builtins.print") as info:
        read_scenarionet(path)
    assert str(path) in str(info.value)


def test_truncated_pickle(womd_pickles, tmp_path):
    path = tmp_path / "cut.pkl"
    path.write_bytes(womd_pickles[0].read_bytes()[:5000])
    with pytest.raises(DataError, match="not a readable ScenarioNet pickle"):
        read_scenarionet(path)


def _rewrite(src: Path, dst: Path, edit) -> Path:
    data = load_scenarionet_dict(src)
    edit(data)
    dst.write_bytes(pickle.dumps(data, protocol=3))
    return dst


def test_missing_sdc(womd_pickles, tmp_path):
    def edit(d):
        d["metadata"]["sdc_id"] = "no-such-track"
        d["metadata"].pop("sdc_track_index", None)

    path = _rewrite(womd_pickles[0], tmp_path / "nosdc.pkl", edit)
    with pytest.raises(ScenarioContentError, match="missing sdc") as info:
        read_scenarionet(path)
    assert str(path) in str(info.value) and info.value.record == 0


def test_nan_state(womd_pickles, tmp_path):
    def edit(d):
        track = next(iter(d["tracks"].values()))
        step = int(np.flatnonzero(track["state"]["valid"])[0])
        track["state"]["position"][step, 0] = np.nan

    path = _rewrite(womd_pickles[0], tmp_path / "nan.pkl", edit)
    with pytest.raises(ScenarioContentError, match="non-finite"):
        read_scenarionet(path)


def test_empty_map(womd_pickles, tmp_path):
    path = _rewrite(womd_pickles[0], tmp_path / "nomap.pkl", lambda d: d.__setitem__("map_features", {}))
    with pytest.raises(ScenarioContentError, match="empty map"):
        read_scenarionet(path)


def test_inspect_json_keys(womd_tfrecords, capsys):
    assert hpp_main(["inspect", "--json", str(womd_tfrecords[0])]) == 0
    records = json.loads(capsys.readouterr().out)
    assert set(records[0]) == {
        "scenario_id",
        "dataset",
        "num_tracks",
        "num_steps",
        "dt",
        "current_index",
        "sdc_index",
        "map_feature_counts",
        "num_traffic_light_steps",
    }
    assert records[0]["num_tracks"] == 83 and records[0]["num_traffic_light_steps"] == 91


def test_inspect_directory_continues_past_bad_files(womd_pickles, tmp_path, capsys):
    shutil.copy(womd_pickles[0], tmp_path / "a_good.pkl")
    (tmp_path / "b_bad.pkl").write_bytes(b"\x80\x03garbage")
    shutil.copy(womd_pickles[1], tmp_path / "c_good.pkl")
    assert hpp_main(["inspect", "--json", str(tmp_path)]) == 1
    captured = capsys.readouterr()
    assert len(json.loads(captured.out)) == 2
    assert "b_bad.pkl" in captured.err and "1 bad files" in captured.err


def test_descriptor_matches_proto(tmp_path):
    pytest.importorskip("grpc_tools")
    proto_dir = REPO / "hpp" / "data" / "proto"
    out = tmp_path / "fresh.desc"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "grpc_tools.protoc",
            f"-I{proto_dir}",
            f"--descriptor_set_out={out}",
            str(proto_dir / "womd_scenario.proto"),
        ],
        check=True,
    )
    assert out.read_bytes() == (proto_dir / "womd_scenario.desc").read_bytes(), (
        "womd_scenario.desc is stale: regenerate it (see hpp/data/proto/__init__.py)"
    )

"""The default --jobs: decided from the recordings' actuators and size, never more workers than pay."""

from __future__ import annotations

import os

import pytest

from piezowatch.ingest.mcap_io import RecordingWriter, recorded_keys
from piezowatch.models.sim import bench_fleet
from piezowatch.monitor import forensics


def _fleet(path, actuators, seconds=0.5):
    with RecordingWriter(path) as w:
        bench_fleet(w, actuators, seconds)
    return path


@pytest.fixture
def four_cores(monkeypatch):
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)


def test_one_actuator_gets_one_job_whatever_its_size(tmp_path, four_cores, monkeypatch):
    monkeypatch.setattr(forensics, "MIN_BYTES_PER_JOB", 1)
    assert forensics.default_jobs([_fleet(tmp_path / "a.mcap", 1)]) == 1


def test_jobs_follow_actuators_and_size(tmp_path, four_cores, monkeypatch):
    rec = _fleet(tmp_path / "a.mcap", 3)
    size = rec.stat().st_size
    assert forensics.default_jobs([rec]) == 1                 # a short file: read before a worker pays
    monkeypatch.setattr(forensics, "MIN_BYTES_PER_JOB", size // 2)
    assert forensics.default_jobs([rec]) == 2                 # two workers' worth of bytes
    monkeypatch.setattr(forensics, "MIN_BYTES_PER_JOB", 1)
    assert forensics.default_jobs([rec]) == 3                 # no more workers than actuators
    assert forensics.default_jobs([rec, _fleet(tmp_path / "b.mcap", 3)]) == 3   # the same 3 in both files
    assert forensics.default_jobs() == 4                      # no files: the cores


def test_channels_of_a_file_cut_short_come_from_between_the_chunks(tmp_path):
    rec = _fleet(tmp_path / "a.mcap", 2)
    whole = recorded_keys(rec)
    assert whole == {f"piezo/bench/act-00{k}/{kind}" for k in (0, 1) for kind in ("iv", "meta")}
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(rec.read_bytes()[: rec.stat().st_size * 2 // 3])   # no summary, no footer
    assert recorded_keys(cut) == whole
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    assert recorded_keys(tmp_path / "junk.mcap") is None
    assert forensics.default_jobs([tmp_path / "junk.mcap"]) >= 1   # unknown actuators: the size decides

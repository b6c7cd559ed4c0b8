import json

import pytest

from lada.train.normalize import read_stats

STATS = {"mean": [0.0] * 7, "std": [1.0] * 7, "min": [-1.0] * 7, "max": [1.0] * 7,
         "q01": [-0.9] * 7, "q99": [0.9] * 7}


def test_reads_the_stats_that_ingest_writes(tmp_path):
    # `lada ingest` keys its stats by dataset name; a bare dict is accepted too
    (tmp_path / "stats.json").write_text(json.dumps({"libero_object": {**STATS, "count": 10}}))
    assert read_stats(tmp_path)["q99"] == [0.9] * 7
    (tmp_path / "stats.json").write_text(json.dumps(STATS))
    assert read_stats(tmp_path)["mean"] == [0.0] * 7
    (tmp_path / "stats.json").write_text(json.dumps({"x": {**STATS, "mean": [float("nan")] * 7}}))
    with pytest.raises(ValueError, match=r"stats.json\[x\].*mean"):
        read_stats(tmp_path)

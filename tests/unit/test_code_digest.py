"""Caches and cluster workers are matched on the package's code, not only on its version number."""

from __future__ import annotations

import pytest

import pipeline
from pipeline.jobs import cache, cluster, common


def package_copy(tmp_path):
    root = tmp_path / "pipeline"
    (root / "jobs").mkdir(parents=True)
    (root / "__init__.py").write_text('__version__ = "0.1.0"\n')
    (root / "jobs" / "track.py").write_text("THRESHOLD = 3\n")
    return root


def test_the_digest_follows_every_source_byte_and_name(tmp_path):
    root = package_copy(tmp_path)
    before = common.sources_digest(root)
    assert common.sources_digest(root) == before  # a pure function of the files
    (root / "notes.txt").write_text("not code")
    assert common.sources_digest(root) == before  # only Python sources count
    (root / "jobs" / "track.py").write_text("THRESHOLD = 4\n")
    edited = common.sources_digest(root)
    assert edited != before
    (root / "jobs" / "track.py").rename(root / "jobs" / "fit.py")
    assert common.sources_digest(root) != edited  # the same bytes in another module


def test_the_package_digest_is_its_own_sources(tmp_path):
    assert common.code_digest() == common.sources_digest(pipeline.__path__[0])


def test_a_stage_key_changes_with_the_code_at_the_same_version(monkeypatch):
    key = cache.content_key("track", {"fps": 240.0})
    assert cache.content_key("track", {"fps": 240.0}) == key
    monkeypatch.setattr(cache, "code_digest", lambda: "0" * 16)  # a commit later, same __version__
    assert cache.content_key("track", {"fps": 240.0}) != key


class FakeClient:
    def __init__(self, identities):
        self.identities = identities

    def run(self, function):
        return self.identities


def test_a_worker_with_other_sources_is_refused_naming_both():
    mine = common.code_identity()
    cluster._check_workers(FakeClient({"tcp://a:1": mine, "tcp://b:2": mine}), "tcp://s:8786")
    other = f"{pipeline.__version__} (code {'f' * 16})"
    with pytest.raises(cluster.ClusterError) as raised:
        cluster._check_workers(FakeClient({"tcp://a:1": mine, "tcp://b:2": other}), "tcp://s:8786")
    message = str(raised.value)
    assert "tcp://b:2" in message and other in message and mine in message and "same sources" in message

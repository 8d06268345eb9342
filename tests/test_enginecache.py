"""photoloc.enginecache: built once, reused, a damaged entry rebuilt (never trusted), refusals remembered."""

from __future__ import annotations

import json

import pytest
import torch

from photoloc import enginecache
from photoloc.errors import ConfigError


class Refused(ConfigError):
    def __init__(self, message, check):
        self.check = check
        super().__init__(message)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("PHOTOLOC_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("PHOTOLOC_ENGINE_CACHE", raising=False)
    return tmp_path / "cache" / "engines"


def counting_build(payload: bytes):
    calls = []

    def build(path):
        calls.append(path)
        path.write_bytes(payload)
    return build, calls


def test_built_once_then_hit(cache):
    build, calls = counting_build(b"model bytes")
    first, hit = enginecache.cached_build({"k": 1}, build, lambda p: p.read_bytes())
    second, hit2 = enginecache.cached_build({"k": 1}, build, lambda p: p.read_bytes())
    assert (first, hit, second, hit2) == (b"model bytes", False, b"model bytes", True) and len(calls) == 1
    assert len(list(cache.glob("*.onnx"))) == 1 and len(list(cache.glob("*.json"))) == 1
    other, hit3 = enginecache.cached_build({"k": 2}, build, lambda p: p.read_bytes())
    assert not hit3 and len(calls) == 2  # another key, another entry


@pytest.mark.parametrize("damage", ["flip", "truncate", "record", "no_record"])
def test_a_damaged_entry_is_rebuilt(cache, damage):
    build, calls = counting_build(b"0123456789" * 100)
    enginecache.cached_build({"k": 1}, build, lambda p: p)
    onnx = next(cache.glob("*.onnx"))
    record = onnx.with_suffix(".json")
    if damage == "flip":
        data = bytearray(onnx.read_bytes())
        data[500] ^= 0xFF
        onnx.write_bytes(bytes(data))
    elif damage == "truncate":
        onnx.write_bytes(onnx.read_bytes()[:300])
    elif damage == "record":
        record.write_text("{half a rec")
    else:
        record.unlink()
    with pytest.warns(UserWarning, match="damaged engine cache entry"):
        data, hit = enginecache.cached_build({"k": 1}, build, lambda p: p.read_bytes())
    assert not hit and data == b"0123456789" * 100 and len(calls) == 2
    assert enginecache.cached_build({"k": 1}, build, lambda p: p.read_bytes())[1]  # whole again


def test_a_refusal_is_remembered(cache):
    calls = []

    def build(path):
        calls.append(1)
        raise Refused("int8 refused: too far from fp32", {"max_position_diff_m": 0.5})
    for _ in range(2):
        with pytest.raises(Refused, match="too far from fp32") as info:
            enginecache.cached_build({"k": "int8"}, build, lambda p: p, refusal=Refused)
    assert len(calls) == 1 and info.value.check == {"max_position_diff_m": 0.5}
    assert "remembered by the engine cache" in str(info.value)


def test_cache_off_and_unwritable(cache, monkeypatch, tmp_path):
    build, calls = counting_build(b"x")
    monkeypatch.setenv("PHOTOLOC_ENGINE_CACHE", "0")
    assert enginecache.cached_build({"k": 1}, build, lambda p: p.read_bytes()) == (b"x", False)
    assert not cache.exists()
    monkeypatch.delenv("PHOTOLOC_ENGINE_CACHE")
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache folder would be")
    monkeypatch.setenv("PHOTOLOC_CACHE", str(blocker))
    with pytest.warns(UserWarning, match="not written"):
        assert enginecache.cached_build({"k": 1}, build, lambda p: p.read_bytes()) == (b"x", False)


def test_model_digest_follows_the_weights():
    a = torch.nn.Linear(3, 2)
    b = torch.nn.Linear(3, 2)
    b.load_state_dict(a.state_dict())
    assert enginecache.model_digest(a) == enginecache.model_digest(b)
    with torch.no_grad():
        b.weight[0, 0] += 1e-6
    assert enginecache.model_digest(a) != enginecache.model_digest(b)


@pytest.mark.slow
def test_localizer_onnx_engine_is_built_once(cache, monkeypatch):
    """Localizer(engine="onnx") twice on the same weights: the second does not export and gives the same poses
    (damaged entries: the tests above)."""
    from photoloc import export
    from photoloc.models import PoseRegressor

    torch.manual_seed(0)
    model = PoseRegressor("resnet18", pretrained="none", input_size=(64, 64))
    images = torch.rand(2, 3, 64, 64)
    first = export.Localizer(model, engine="onnx")(images)
    entry = next(cache.glob("*.json"))
    assert json.loads(entry.read_text())["key"]["precision"] == "fp32"

    def no_export(*args, **kwargs):
        raise AssertionError("exported again despite the cache")
    monkeypatch.setattr(export, "export_onnx", no_export)
    second = export.Localizer(model, engine="onnx")(images)
    assert torch.equal(first[0], second[0]) and torch.equal(first[1], second[1])


def _age(cache, seconds_ago: dict[str, float]) -> None:
    """Set the last-use time of entries (by the payload their model holds) to `seconds_ago`."""
    import os
    import time

    for record in cache.glob("*.json"):
        if record.name.count(".") == 1:
            payload = record.with_suffix(".onnx").read_bytes()[:1].decode()
            stamp = time.time() - seconds_ago[payload]
            os.utime(record, (stamp, stamp))


def test_the_cache_keeps_its_bound_least_recently_used_out(cache, monkeypatch):
    monkeypatch.setenv("PHOTOLOC_ENGINE_CACHE_MB", "0.0025")  # 2500 bytes: two entries of 1000
    for k in "ab":
        enginecache.cached_build({"k": k}, counting_build(k.encode() * 1000)[0], lambda p: p)
    _age(cache, {"a": 30, "b": 60})  # b is the older one...
    assert enginecache.cached_build({"k": "b"}, counting_build(b"?")[0], lambda p: p)[1]  # ...until this hit
    enginecache.cached_build({"k": "c"}, counting_build(b"c" * 1000)[0], lambda p: p)
    left = sorted(p.read_bytes()[:1].decode() for p in cache.glob("*.onnx"))
    assert left == ["b", "c"] and len(enginecache.entries(cache)) == 2  # a, least recently used, went out
    assert sum(size for _, size, _ in enginecache.entries(cache)) <= 2500
    other = cache / "notes.txt"  # never a file the cache did not write
    other.write_text("mine")
    monkeypatch.setenv("PHOTOLOC_ENGINE_CACHE_MB", "0.001")
    enginecache.cached_build({"k": "d"}, counting_build(b"d" * 1000)[0], lambda p: p)
    assert sorted(p.read_bytes()[:1].decode() for p in cache.glob("*.onnx")) == ["d"] and other.exists()


def test_a_bad_bound_is_refused_before_building(cache, monkeypatch):
    build, calls = counting_build(b"x")
    for bad in ("lots", "0", "-5", "inf"):
        monkeypatch.setenv("PHOTOLOC_ENGINE_CACHE_MB", bad)
        with pytest.raises(ConfigError, match="PHOTOLOC_ENGINE_CACHE_MB"):
            enginecache.cached_build({"k": 1}, build, lambda p: p)
    assert calls == []


def test_an_alias_finds_the_entry_and_only_a_whole_one(cache, monkeypatch):
    alias = {"engine": "e", "weights": {"sha256": "abc"}}
    assert enginecache.find_alias(alias) is None
    build, calls = counting_build(b"model" * 100)
    path, hit = enginecache.cached_build({"model": "content digest"}, build, lambda p: p, alias=alias)
    assert not hit and enginecache.find_alias(alias) == path
    assert enginecache.find_alias({"engine": "e", "weights": {"sha256": "abd"}}) is None
    path.write_bytes(b"tampered" * 60)  # a damaged entry is never found by its alias
    assert enginecache.find_alias(alias) is None
    monkeypatch.setenv("PHOTOLOC_ENGINE_CACHE_MB", "0.0001")  # the entry goes out with the next write...
    with pytest.warns(UserWarning, match="damaged"):
        enginecache.cached_build({"model": "content digest"}, build, lambda p: p)
    enginecache.cached_build({"model": "another"}, counting_build(b"z" * 500)[0], lambda p: p)
    assert enginecache.find_alias(alias) is None and not list(cache.glob("*.alias.json"))  # ...and its alias


def test_the_descriptor_key_is_what_the_descriptor_computes():
    """features_digest: the same trunk with another (random) head gives the same key, another trunk weight or
    backbone another key; the whole-model digest (the old key) changes with the head."""
    from photoloc.export import features_digest
    from photoloc.models import PoseRegressor

    torch.manual_seed(0)
    a = PoseRegressor("resnet18", pretrained="none")
    torch.manual_seed(1)
    b = PoseRegressor("resnet18", pretrained="none")
    b.backbone.load_state_dict(a.backbone.state_dict())
    assert enginecache.model_digest(a) != enginecache.model_digest(b)  # the heads differ
    assert features_digest(a) == features_digest(b)
    with torch.no_grad():
        b.backbone.conv1.weight[0, 0, 0, 0] += 1e-6
    assert features_digest(a) != features_digest(b)

import torch

from lfo.models.feature_cache import VideoFeatureCache, episode_video_keys


def test_cache_computes_each_named_video_once_while_started_and_nothing_otherwise():
    calls = []

    def compute(value):
        calls.append(value)
        return torch.tensor([value])

    cache = VideoFeatureCache()
    assert cache.get(("test", 0), lambda: compute(1.0)).item() == 1.0 and len(cache) == 0  # off: not kept
    cache.start()
    first = cache.get(("test", 0), lambda: compute(2.0))
    assert cache.get(("test", 0), lambda: compute(3.0)) is first  # kept: not computed again
    cache.get(None, lambda: compute(4.0))
    cache.get(None, lambda: compute(5.0))  # an unnamed video is computed every time
    assert calls == [1.0, 2.0, 4.0, 5.0] and len(cache) == 1
    cache.stop()
    assert not cache.active and len(cache) == 0
    cache.start()
    assert cache.get(("test", 0), lambda: compute(6.0)).item() == 6.0  # a new evaluation starts empty


def test_episode_video_keys_name_each_side_or_none():
    batch = {"support_x": torch.zeros(3, 2), "support_video": torch.tensor([4, -1, 0]),
             "query_video": torch.tensor([5, 6, -1])}
    assert list(episode_video_keys(batch, "val")) == [(("val", 4), ("val", 5)), (None, ("val", 6)), (("val", 0), None)]
    anonymous = {"support_x": torch.zeros(2, 2)}  # no *_video entries: no video is named
    assert list(episode_video_keys(anonymous, "val")) == [(None, None), (None, None)]

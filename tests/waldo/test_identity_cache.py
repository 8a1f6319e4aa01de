import numpy as np

from waldo.identity_cache import IdentityCache


def test_values_are_computed_once_per_array_and_tag_and_evicted_least_recently_used():
    cache: IdentityCache[int] = IdentityCache(2)
    calls = []

    def compute(v: int):
        return lambda: calls.append(v) or v

    a, b, c = np.zeros(3), np.zeros(3), np.ones(3)  # a and b are equal but not the same array
    assert cache.get(a, compute(1)) == 1 and cache.get(a, compute(9)) == 1
    assert cache.get(b, compute(2)) == 2  # identity, not equality, keys the cache
    assert cache.get(a, compute(3), tag="other") == 3  # and the tag
    assert len(cache) == 2 and calls == [1, 2, 3]
    # a (untagged) was least recently used and went; b stays
    assert cache.get(b, compute(8)) == 2
    assert cache.get(a, compute(4)) == 4
    assert cache.get(c, compute(5)) == 5 and calls == [1, 2, 3, 4, 5]

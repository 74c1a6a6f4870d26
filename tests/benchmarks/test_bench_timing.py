"""benchmarks.common.timed_side_by_side: every call compiled first, then rounds that alternate the order."""
from benchmarks.common import timed_side_by_side


def test_side_by_side_alternates_the_order_and_times_every_round():
    log = []

    def make(name):
        def fn(x):
            log.append(name)
            return x + 1
        return fn

    res = timed_side_by_side({"a": (make("a"), (1,)), "b": (make("b"), (10,))}, repeats=3)
    # first calls (compile) in the given order, then A B, B A, A B
    assert log == ["a", "b", "a", "b", "b", "a", "a", "b"]
    assert set(res) == {"a", "b"}
    for k, want in (("a", 2), ("b", 11)):
        first, times, out = res[k]
        assert out == want and len(times) == 3 and first >= 0 and all(t >= 0 for t in times)

"""``settle_heap``: what is alive when it runs is out of every later full GC pass."""

import gc

from rehab.lifecycle import settle_heap


def test_settled_objects_are_frozen_and_later_passes_walk_only_new_ones():
    walked: list[int] = []

    def count(phase, info):
        if phase == "stop" and info["generation"] == 2:
            walked.append(len(gc.get_objects(generation=2)))

    before = [[i] for i in range(20000)]  # start-up's heap stand-in: 20,000 tracked lists
    try:
        frozen = settle_heap("test")
        assert frozen >= len(before) and gc.get_freeze_count() == frozen
        assert all(not gc.is_finalized(x) for x in before[:3]) and before[-1] == [19999]
        gc.callbacks.append(count)
        after = [[i] for i in range(100)]
        gc.collect()
        assert walked and walked[-1] < len(before)  # the frozen lists are not in generation 2
        assert after[-1] == [99]
    finally:
        if count in gc.callbacks:
            gc.callbacks.remove(count)
        gc.unfreeze()

"""Node helpers: the garbage-collector freeze of start-up objects."""
import gc

from openpano_ros.core.pipeline.process_tuning import freeze_startup_objects


def test_freeze_moves_live_objects_out_of_the_collector():
    kept = [[] for _ in range(1000)]
    try:
        freeze_startup_objects()
        assert gc.get_freeze_count() >= len(kept)
    finally:
        gc.unfreeze()

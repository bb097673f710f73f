"""parallel_map: order, threads used, errors, helper threads reused (none started per call) and named
for the kernel; row_chunks coverage."""
import os
import threading
import time

import pytest

from openpano_ros.core.formation.runtime.render_threads import helper_threads_started, parallel_map, row_chunks


def test_results_keep_item_order_and_use_the_threads():
    names = set()

    def work(k):
        names.add(threading.get_ident())
        time.sleep(0.01 * (k % 3))
        return k * k

    assert parallel_map(work, list(range(9)), 3) == [k * k for k in range(9)]
    assert len(names) == 3
    before = threading.active_count(), helper_threads_started()
    for _ in range(20):  # the same helpers again: no thread per call
        assert parallel_map(work, list(range(4)), 3) == [0, 1, 4, 9]
    assert (threading.active_count(), helper_threads_started()) == before
    names.clear()
    assert parallel_map(work, [1, 2], 1) == [1, 4] and names == {threading.get_ident()}


@pytest.mark.skipif(not os.path.isdir('/proc/self/task'), reason='kernel thread names are read from /proc (Linux)')
def test_helpers_carry_their_name_to_the_kernel():
    """What `top -H` and bench-nodes' thread breakdown show for a render helper."""
    def kernel_name(_):
        return open(f'/proc/self/task/{threading.get_native_id()}/comm').read().strip()

    barrier = threading.Barrier(2, timeout=30)  # both items at once: one runs on a helper
    names = parallel_map(lambda k: (barrier.wait(), kernel_name(k))[1], [0, 1], 2)
    assert 'openpano-render' in names


def test_first_error_is_raised_after_all_threads_stopped():
    def work(k):
        if k == 2:
            raise KeyError('camera 2')
        return k

    parallel_map(work, [0, 1], 2)
    before = threading.active_count()
    with pytest.raises(KeyError, match='camera 2'):
        parallel_map(work, list(range(6)), 2)
    assert threading.active_count() == before
    assert parallel_map(work, [0, 1, 3], 2) == [0, 1, 3]  # the helpers survive an error
    with pytest.raises(ValueError, match='threads must be >= 1'):
        parallel_map(work, [0], 0)


@pytest.mark.parametrize('height, pieces', [(640, 8), (7, 3), (5, 9), (1, 1)])
def test_row_chunks_cover_every_row_once(height, pieces):
    chunks = row_chunks(height, pieces)
    assert chunks[0][0] == 0 and chunks[-1][1] == height
    assert all(a < b for a, b in chunks) and all(b == c for (_, b), (c, _) in zip(chunks, chunks[1:]))

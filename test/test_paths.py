"""Fast DDS shared-memory segments of ended processes (paths.dead_shm_segments / remove_dead_shm_segments)."""
import os
import subprocess
import sys
import time

from openpano_ros.paths import dead_shm_segments, remove_dead_shm_segments


def _segment(directory, name, age_s, size=1000):
    (directory / name).write_bytes(bytes(size))
    lock = directory / f'{name}_el'
    lock.touch()
    os.utime(lock, (time.time() - age_s,) * 2)
    return directory / name


def test_only_unlocked_old_segments_are_dead_and_removed_with_their_locks(tmp_path):
    ended = _segment(tmp_path, 'fastrtps_00000000000000aa', 60, size=4096)
    alive = _segment(tmp_path, 'fastrtps_00000000000000bb', 60)
    young = _segment(tmp_path, 'fastrtps_00000000000000cc', 5)
    port = _segment(tmp_path, 'fastrtps_port7000', 60)
    holder = ('import fcntl, os, sys\n'
              'fcntl.flock(os.open(sys.argv[1], os.O_RDONLY), fcntl.LOCK_EX)\n'
              'print("locked", flush=True)\n'
              'sys.stdin.read()\n')
    owner = subprocess.Popen([sys.executable, '-c', holder, f'{alive}_el'], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert owner.stdout is not None and owner.stdout.readline() == 'locked\n'
        assert dead_shm_segments(tmp_path) == [ended]
        assert remove_dead_shm_segments(tmp_path) == (1, 4096)
        left = {p.name for p in tmp_path.iterdir()}
        assert left == {name + suffix for name in (alive.name, young.name, port.name) for suffix in ('', '_el')}
    finally:
        owner.communicate('', timeout=60)
    assert dead_shm_segments(tmp_path) == [alive]  # its owner has ended now
    assert dead_shm_segments(tmp_path, min_age_s=0) == [alive, young]

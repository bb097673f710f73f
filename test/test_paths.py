"""Fast DDS shared memory (paths): segments of ended processes, a /dev/shm too small for the profile."""
import os
import subprocess
import sys
import time
from types import SimpleNamespace

from openpano_ros.paths import dead_shm_segments, fastdds_profile, remove_dead_shm_segments, shm_shortfall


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


def _free(monkeypatch, mib):
    monkeypatch.setattr(os, 'statvfs', lambda _: SimpleNamespace(f_bavail=mib * 256, f_frsize=4096))


def test_a_shared_memory_directory_smaller_than_the_profiles_segment_is_one_warning(tmp_path, monkeypatch):
    monkeypatch.delenv('FASTDDS_DEFAULT_PROFILES_FILE', raising=False)
    monkeypatch.setenv('FASTRTPS_DEFAULT_PROFILES_FILE', fastdds_profile())  # the shipped 128 MiB segment
    _free(monkeypatch, 64)  # a container's default /dev/shm
    warning = shm_shortfall(tmp_path)
    assert f'{tmp_path} has 64 MiB free, less than the 128 MiB' in warning and fastdds_profile() in warning
    assert '--shm-size' in warning and '\n' not in warning
    _free(monkeypatch, 128)
    assert shm_shortfall(tmp_path) == ''
    no_segment = tmp_path / 'udp_only.xml'
    no_segment.write_text('<profiles><participant profile_name="p"/></profiles>')
    monkeypatch.setenv('FASTRTPS_DEFAULT_PROFILES_FILE', str(no_segment))
    _free(monkeypatch, 1)
    assert shm_shortfall(tmp_path) == ''
    monkeypatch.delenv('FASTRTPS_DEFAULT_PROFILES_FILE')
    assert shm_shortfall(tmp_path) == ''  # Fast DDS's builtin 512 KB segment

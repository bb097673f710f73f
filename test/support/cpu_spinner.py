"""A child process that burns a known amount of CPU on request, for the CPU accounting tests."""
import subprocess
import sys

# spins for the CPU seconds of each line it reads, then answers; its arguments only name it
SPINNER = ('import sys, time\n'
           'for line in sys.stdin:\n'
           '    end = time.process_time() + float(line)\n'
           '    while time.process_time() < end:\n'
           '        pass\n'
           '    print("done", flush=True)\n')


def spinner(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, '-c', SPINNER, *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True)


def spin(child: subprocess.Popen, cpu_s: float) -> None:
    """Let `child` burn `cpu_s` seconds of CPU and wait until it has."""
    child.stdin.write(f'{cpu_s}\n')
    child.stdin.flush()
    assert child.stdout.readline() == 'done\n'

"""Runs a command and prints its exit status, its output and its peak resident memory
(ru_maxrss of the child, KiB on Linux): the memory bound tests of tests/adversarial.rs."""
import resource
import subprocess
import sys

r = subprocess.run(sys.argv[1:], capture_output=True, text=True)
print(r.stdout, end="")
print(r.stderr, end="")
print(f"exit {r.returncode}")
print(f"peak_rss_kib {resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss}")

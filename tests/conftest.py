import os
import shutil
from pathlib import Path


def pytest_report_header(config):
    if Path("/sys/class/net/vcan0").exists():
        transport = "socketcan on vcan0"
    elif os.geteuid() == 0 and shutil.which("ip"):
        transport = "python-can udp_multicast inside a private network namespace (no vcan0 on this kernel)"
    else:
        transport = "none available (HIL tests skip, and fail under CI=true)"
    return f"HIL transport: {transport}"

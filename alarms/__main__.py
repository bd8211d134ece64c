"""Entry point of the `alarms` service process."""

from alarms._service import build
from cell import run_service

if __name__ == "__main__":
    run_service("alarms", build)

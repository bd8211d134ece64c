"""Entry point of the `cell.approval` service process."""

from cell._runtime import run_service
from cell.approval._service import build

if __name__ == "__main__":
    run_service("cell.approval", build)

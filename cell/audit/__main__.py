"""Entry point of the `cell.audit` service process."""

from cell._runtime import run_service
from cell.audit._service import build

if __name__ == "__main__":
    run_service("cell.audit", build)

"""Entry point of the `jobs` service process."""

from cell import run_service
from jobs._service import build

if __name__ == "__main__":
    run_service("jobs", build)

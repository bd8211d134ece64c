"""Entry point of the `web` service process."""

from cell import run_service
from web._service import build

if __name__ == "__main__":
    run_service("web", build)

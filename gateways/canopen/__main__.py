"""Entry point of the `gateways.canopen` service process."""

from cell import run_service
from gateways.canopen._service import build

if __name__ == "__main__":
    run_service("gateways.canopen", build)

"""Entry point of the `gateways.plc` service process."""

from cell import run_service
from gateways.plc._service import build

if __name__ == "__main__":
    run_service("gateways.plc", build)

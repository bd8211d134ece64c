"""Entry point of the `gateways.mes` service process."""

from cell import run_service
from gateways.mes._service import prepare

if __name__ == "__main__":
    run_service("gateways.mes", prepare=prepare)

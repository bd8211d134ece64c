"""The console's word on how the operating system confines the services (issue 11).

Every service confines itself at start (`cell._sandbox.confine`) on the same kernel, so what
the console's own process reports stands for the cell. The status page shows a warning when the
kernel could not enforce all of it, or when the services share one uid.
"""

from __future__ import annotations

from typing import Any, cast

from fastapi import FastAPI

from web._console import console_of
from web._models import ConfinementOut


def give_confinement(app: FastAPI, report: dict[str, Any], *, own_user: bool) -> None:
    """Hand the console app its process's confinement report (`Confinement.as_dict()`)."""
    console_of(app).hub.confinement = ConfinementOut(
        state=cast(Any, report["state"]),
        landlock_abi=int(report["landlock_abi"]),
        enforced=[str(item) for item in report["enforced"]],
        not_enforced=[str(item) for item in report["not_enforced"]],
        own_user=own_user,
    )

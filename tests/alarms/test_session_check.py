"""The alarm service takes the person and the roles from the identity service, not the relay."""

from __future__ import annotations

import pytest

from cell import ActionRefusal, Actor, AlarmAction, Role, schema
from cell._alarmcaps import AlarmActionsClient
from cell._approvalcaps import IdentityClient
from cell._launcher import Launcher

pytestmark = pytest.mark.timeout(60)


async def _as_web(launcher: Launcher, capability: str) -> object:
    wrapper = await launcher._wrap_grant("web", capability)
    return schema.CAPABILITY_INTERFACES[capability]._new_client(wrapper)


async def test_a_forged_admin_without_a_session_is_refused(launcher: Launcher) -> None:
    actions = AlarmActionsClient(await _as_web(launcher, "alarmActions"))
    forged = Actor(service="web", person="admin", terminal="forged")
    result = await actions.act(
        "safety.estop", AlarmAction.OUT_OF_SERVICE, forged, frozenset({Role.ADMIN}), "x", 0
    )
    assert not result.done
    assert "session" in result.reason


async def test_the_sessions_roles_win_over_the_roles_relayed(launcher: Launcher) -> None:
    identity = IdentityClient(await _as_web(launcher, "identity"))
    login = await identity.login("viewer", "viewer-sim", "test")
    assert login.ok and login.session is not None
    actions = AlarmActionsClient(await _as_web(launcher, "alarmActions"))
    # The relay claims the viewer is an admin; the alarm service asks Identity and refuses.
    result = await actions.act(
        "safety.estop",
        AlarmAction.ACK,
        Actor(service="web", person="viewer", terminal="test"),
        frozenset({Role.ADMIN}),
        "seen",
        0,
        session_token=login.session.token,
    )
    assert not result.done
    assert result.refusal is ActionRefusal.ROLE

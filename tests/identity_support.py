"""A person's identity session in a real cell, for tests that hold a service's grants.

The services that act take the person from an identity session (DESIGN §2), so a test that
calls JobOrders as the web does logs in through the web's own Identity grant first."""

from __future__ import annotations

from cell import Actor, IdentityClient, schema
from cell._launcher import Launcher


async def logged_in(
    launcher: Launcher,
    username: str = "op1",
    password: str = "op1-sim",
    *,
    holder: str = "web",
    terminal: str = "test-console",
) -> Actor:
    """`holder`'s actor for `username`, with the session the identity service opened."""
    await launcher.wait_up("cell.approval", 30)
    wrapper = await launcher._wrap_grant(holder, "identity", wait=True)
    identity = IdentityClient(schema.identity.Identity._new_client(wrapper))
    result = await identity.login(username, password, terminal)
    assert result.ok and result.session is not None, result.reason
    return Actor(holder, username, terminal, session=result.session.token)

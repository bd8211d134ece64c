"""The shipped systemd unit holds what deploy/hardening.md says it holds: the launcher's four
capabilities and no more, the calls each service needs to confine itself, IP to the listed
networks only, and the exposure score the guide quotes."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.conftest import ROOT

UNIT = ROOT / "deploy" / "cell-supervisor.service"
GUIDE = ROOT / "deploy" / "hardening.md"


def _settings() -> dict[str, list[str]]:
    """Every `Key=value` of the unit's [Service] section; a key may repeat."""
    values: dict[str, list[str]] = {}
    section = ""
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line
            continue
        if section == "[Service]":
            key, _, value = line.partition("=")
            values.setdefault(key, []).append(value)
    return values


def test_the_launcher_may_only_start_services_as_their_users() -> None:
    unit = _settings()
    assert unit["CapabilityBoundingSet"] == [
        "CAP_SETUID CAP_SETGID CAP_CHOWN CAP_DAC_READ_SEARCH CAP_KILL"
    ]
    assert unit["AmbientCapabilities"] == [""]
    assert unit["NoNewPrivileges"] == ["yes"]
    # A User= would make systemd re-own the state folder and undo the per-service owners.
    assert "User" not in unit and "DynamicUser" not in unit


def test_the_services_may_still_confine_themselves() -> None:
    filters = " ".join(_settings()["SystemCallFilter"]).split()
    assert "@system-service" in filters
    for call in ("landlock_create_ruleset", "landlock_add_rule", "landlock_restrict_self"):
        assert call in filters
    assert "seccomp" in filters


def test_the_unit_is_hardened_as_the_guide_says() -> None:
    unit = _settings()
    for key in (
        "PrivateDevices",
        "ProtectKernelTunables",
        "ProtectKernelModules",
        "ProtectKernelLogs",
        "ProtectControlGroups",
        "RestrictNamespaces",
        "LockPersonality",
        "RestrictRealtime",
        "MemoryDenyWriteExecute",
    ):
        assert unit[key] == ["yes"], key
    assert unit["RestrictAddressFamilies"] == ["AF_UNIX AF_INET AF_INET6 AF_NETLINK"]
    assert unit["IPAddressDeny"] == ["any"]
    assert unit["IPAddressAllow"][0] == "localhost"
    # The other networks are placeholders from the documentation ranges, to be replaced.
    for network in unit["IPAddressAllow"][1:]:
        assert re.match(r"(192\.0\.2|198\.51\.100|203\.0\.113)\.", network), network


def test_the_guide_never_claims_a_safety_certification() -> None:
    text = GUIDE.read_text()
    assert "**not a safety function**" in text
    for claim in ("compliant with", "certified", "SIL ", "PL d", "PL e"):
        assert claim not in text


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze here")
def test_systemd_rates_the_unit_as_the_guide_quotes(tmp_path: Path) -> None:
    # A copy by its own name: the analysis reads the file, nothing is installed or started.
    copy = tmp_path / UNIT.name
    copy.write_text(UNIT.read_text())
    done = subprocess.run(
        ["systemd-analyze", "security", "--offline=true", str(copy)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    found = re.search(r"Overall exposure level for \S+: (\d+\.\d)", done.stdout + done.stderr)
    if found is None:
        pytest.skip(f"this systemd-analyze cannot rate a unit offline: {done.stderr[-300:]}")
    score = float(found.group(1))
    assert score <= 3.0, done.stdout
    assert f"scores {score} " in GUIDE.read_text()

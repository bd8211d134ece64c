"""Client application certificates against the trust store, and its outbox into the ledger.

A client's channel certificate is checked when it creates a session: a trusted one passes, an
unknown one is filed under `rejected/` and refused (in `--sim` trusted on first use), one an
administrator rejected stays rejected. `cell certs trust|reject` leave their changes in the
store's outbox; `ledger_trust_changes` copies them into the ledger, at start and then every
`TRUST_STORE_PERIOD_S` (`follow_trust_store`).
"""

from __future__ import annotations

import datetime
import logging
from typing import Any

from asyncua import ua
from asyncua.common.utils import ServiceError
from cryptography import x509
from cryptography.hazmat.primitives.serialization import Encoding

from cell import Clock, Settings
from cell._certs import CertificateStore, application_uri_of, thumbprint_of
from cell._types import AuditEntryDraft
from gateways.mes._securityledger import Recorder, _Ledger

log = logging.getLogger(__name__)

TRUST_STORE_PERIOD_S = 5.0


class _ClientCertificates:
    """Checks client application certificates against the trust store, with the ledger."""

    def __init__(self, store: CertificateStore, sim: bool, clock: Clock, ledger: _Ledger) -> None:
        self._store = store
        self._sim = sim
        self._clock = clock
        self._ledger = ledger

    def _now(self) -> datetime.datetime:
        return datetime.datetime.fromtimestamp(self._clock.wall_ns() / 1e9, datetime.UTC)

    def _check_form(self, cert: x509.Certificate, application_uri: str) -> None:
        now = self._now()
        if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            raise ServiceError(ua.StatusCodes.BadCertificateTimeInvalid)
        if application_uri and application_uri_of(cert) != application_uri:
            try:
                san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName)
                uris = san.value.get_values_for_type(x509.UniformResourceIdentifier)
            except x509.ExtensionNotFound:
                uris = []
            if application_uri not in uris:
                raise ServiceError(ua.StatusCodes.BadCertificateUriInvalid)

    async def check(self, der: bytes, application_uri: str, peer: str) -> None:
        """Accept a trusted certificate; file and refuse an unknown one (sim: trust it)."""
        try:
            cert = x509.load_der_x509_certificate(der)
        except ValueError as err:
            raise ServiceError(ua.StatusCodes.BadCertificateInvalid) from err
        self._check_form(cert, application_uri)
        if self._store.is_trusted(der):
            return
        thumbprint = thumbprint_of(der)
        subject = cert.subject.rfc4514_string()
        if self._sim and self._store.state_of(thumbprint) is None:
            self._store.record_seen(der, "trusted")
            log.warning(
                "sim: trusted the client certificate %s (%s) from %s on first use",
                thumbprint,
                subject,
                peer,
            )
            await self._ledger.note(
                "opcua.cert_trusted_on_first_use",
                "ok",
                parameters={"thumbprint": thumbprint, "subject": subject, "peer": peer},
            )
            return
        if self._store.record_seen(der, "rejected"):
            log.warning(
                "refused the unknown client certificate %s (%s) from %s; "
                "`cell certs trust %s` trusts it",
                thumbprint,
                subject,
                peer,
                thumbprint[:16],
            )
            await self._ledger.note(
                "opcua.cert_rejected_unknown",
                "refused",
                parameters={"thumbprint": thumbprint, "subject": subject, "peer": peer},
            )
        raise ServiceError(ua.StatusCodes.BadCertificateUntrusted)

    async def recheck(self, cert: x509.Certificate, description: Any) -> None:
        """asyncua's own CreateSession hook: trusted already, or refused; no side effects."""
        der = cert.public_bytes(Encoding.DER)
        self._check_form(cert, str(description.ApplicationUri or ""))
        if not self._store.is_trusted(der):
            raise ServiceError(ua.StatusCodes.BadCertificateUntrusted)


async def ledger_trust_changes(store: CertificateStore, record: Recorder) -> int:
    """Copy `cell certs trust|reject` changes from the outbox into the ledger; how many."""
    copied = 0
    for change in store.pending_changes():
        await record(
            AuditEntryDraft(
                action=change.action,
                result="ok",
                parameters={
                    "thumbprint": change.thumbprint,
                    "subject": change.subject,
                    "by": change.by,
                    "at_ns": change.at_ns,
                    "file": change.path.name,
                },
            )
        )
        store.mark_ledgered(change)
        copied += 1
    return copied


async def follow_trust_store(
    settings: Settings, record: Recorder, clock: Clock, period_s: float = TRUST_STORE_PERIOD_S
) -> None:
    """Run for the life of the service: ledger the trust-store outbox every `period_s`."""
    store = CertificateStore(settings.state_path)
    failing = False
    while True:
        try:
            copied = await ledger_trust_changes(store, record)
            if copied:
                log.info("ledgered %d trust-store change(s) made by `cell certs`", copied)
            if failing:
                log.info("the trust-store outbox reaches the ledger again")
            failing = False
        except Exception as err:
            if not failing:
                log.error("cannot ledger the trust-store outbox (will retry): %s", err)
            failing = True
        await clock.sleep(period_s)

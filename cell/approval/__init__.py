"""The operator-approval service: requests, signatures, leases and the identity store."""

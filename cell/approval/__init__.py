"""The operator-approval service: requests, signatures, leases and the identity store."""

from cell.approval._accounts import (
    IdentityError,
    InvalidUserError,
    UnknownUserError,
    UserExistsError,
    default_hasher,
    normalize_user_name,
    sim_hasher,
)
from cell.approval._approvalpolicy import (
    ASK_ROLES,
    POLICIES,
    REVOKE_ROLES,
    SIGN_ROLES,
    ActionPolicy,
)
from cell.approval._cli import add_user_commands, run_user_command
from cell.approval._db import StoreError
from cell.approval._drivechecks import drive_action_precondition, own_alarm_keys
from cell.approval._drivecommands import DriveCommands, DrivePort
from cell.approval._frames import CommandPort, FrameIssuer
from cell.approval._identity import (
    NO_USERS,
    SIM_USERS,
    WRONG_CREDENTIALS,
    Authentication,
    IdentityService,
    SessionPolicy,
)
from cell.approval._identitystore import IdentityStore, identity_db_path
from cell.approval._leaseregistry import LeaseRegistry
from cell.approval._leases import CycleLease
from cell.approval._leaseterms import ExecutionLog, LeaseEnd, LeasePolicy, ProgramTiming
from cell.approval._motion import GuardPolicy, MotionGuard
from cell.approval._passwordlimits import (
    AuthFailure,
    CredentialUse,
    LoginLimiter,
    LoginLimits,
    NameLimiter,
    SignatureLimits,
)
from cell.approval._preconditions import (
    alarm_precondition,
    cell_precondition,
    drive_problems,
    drives_precondition,
    fault_reset_precondition,
    positively_stopped,
)
from cell.approval._recovery import INTERRUPTED
from cell.approval._requests import ApprovalService
from cell.approval._store import ApprovalStore, approvals_db_path
from cell.approval._useradmin import UserAdminService

__all__ = [
    "ASK_ROLES",
    "INTERRUPTED",
    "NO_USERS",
    "POLICIES",
    "REVOKE_ROLES",
    "SIGN_ROLES",
    "SIM_USERS",
    "WRONG_CREDENTIALS",
    "ActionPolicy",
    "ApprovalService",
    "ApprovalStore",
    "AuthFailure",
    "Authentication",
    "CommandPort",
    "CredentialUse",
    "CycleLease",
    "DriveCommands",
    "DrivePort",
    "ExecutionLog",
    "FrameIssuer",
    "GuardPolicy",
    "IdentityError",
    "IdentityService",
    "IdentityStore",
    "InvalidUserError",
    "LeaseEnd",
    "LeasePolicy",
    "LeaseRegistry",
    "LoginLimiter",
    "LoginLimits",
    "MotionGuard",
    "NameLimiter",
    "ProgramTiming",
    "SessionPolicy",
    "SignatureLimits",
    "StoreError",
    "UnknownUserError",
    "UserAdminService",
    "UserExistsError",
    "add_user_commands",
    "alarm_precondition",
    "approvals_db_path",
    "cell_precondition",
    "default_hasher",
    "drive_action_precondition",
    "drive_problems",
    "drives_precondition",
    "fault_reset_precondition",
    "identity_db_path",
    "normalize_user_name",
    "own_alarm_keys",
    "positively_stopped",
    "run_user_command",
    "sim_hasher",
]

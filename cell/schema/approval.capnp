@0x88ecd8699b01b03f;
# Operator approval: requests, signatures and the leases they mint.

using Common = import "/common.capnp";
using Safety = import "/safety.capnp";
using Cell = import "/cell.capnp";

enum ApprovalAction {
  # What can be asked for.
  runProgram @0;
  # Select a program and run up to N cycles of it.
  resumeAfterTrip @1;
  faultReset @2;
  driveEnable @3;
}

enum ApprovalState {
  pending @0;
  approved @1;
  rejected @2;
  expired @3;
  cancelled @4;
  executed @5;
  failed @6;
}

struct ApprovalRequest {
  # What a requester asks to be approved.
  action @0 :ApprovalAction;
  jobOrderId @1 :Text;
  program @2 :UInt16;
  runs @3 :UInt32;
  requester @4 :Common.Actor;
  via @5 :Text;
  # `web`, `mes` or `cli`.
}

struct ApprovalRecord {
  # A request as the approval service keeps it.
  id @0 :Text;
  request @1 :ApprovalRequest;
  state @2 :ApprovalState;
  requestedAtNs @3 :Int64;
  expiresAtNs @4 :Int64;
  safetyThen @5 :Safety.SafetySnapshot;
  modeThen @6 :Cell.RobotMode;
  decidedBy @7 :Text;
  decidedAtNs @8 :Int64;
  meaning @9 :Text;
  comment @10 :Text;
}

struct Signature {
  # A person's signature, verified by the approval service itself.
  username @0 :Text;
  password @1 :Text;
  # Re-entered at signing; never stored.
  meaning @2 :Text;
  # `approve` or `reject`.
  comment @3 :Text;
  terminal @4 :Text;
}

struct Decision {
  # The outcome of a signing attempt.
  accepted @0 :Bool;
  reason @1 :Text;
  # Why a signature was refused (wrong password, four-eyes, expired, role, unsafe, ...).
  record @2 :ApprovalRecord;
}

interface CycleLease {
  # Holding this cap grants authority to run the approved program for at most the approved
  # number of cycles, until it expires or is revoked. It dies on a safety trip or a mode change.
  run @0 () -> (result :Cell.CommandResult);
  # Select the program and start it.
  hold @1 () -> (result :Cell.CommandResult);
  resume @2 () -> (result :Cell.CommandResult);
  finish @3 () -> (result :Cell.CommandResult);
  # Stop the cycle and end the lease.
  state @4 () -> (alive :Bool, reason :Text, cyclesAllowed :UInt32, expiresAtNs :Int64);
}

interface ApprovalTicket {
  # Holding this cap lets a requester follow one request; dropping it does not cancel it.
  status @0 () -> (record :ApprovalRecord);
  lease @1 () -> (granted :Bool, reason :Text, lease :CycleLease);
  # Wait until the request is decided; a lease when approved.
  cancel @2 () -> ();
}

interface ApprovalRequests {
  # Holding this cap grants authority to ask for approval; it grants no way to approve.
  ask @0 (request :ApprovalRequest) -> (accepted :Bool, reason :Text, ticket :ApprovalTicket);
}

struct LeaseInfo {
  id @0 :Text;
  approvalId @1 :Text;
  program @2 :UInt16;
  cyclesAllowed @3 :UInt32;
  expiresAtNs @4 :Int64;
  holder @5 :Text;
}

interface ApprovalDesk {
  # Holding this cap grants authority to list requests and to sign them as the person whose
  # credentials come with each signature; the service verifies the credentials itself.
  pending @0 () -> (requests :List(ApprovalRecord));
  sign @1 (approvalId :Text, signature :Signature) -> (decision :Decision);
  leases @2 () -> (leases :List(LeaseInfo));
  revokeLease @3 (leaseId :Text, signature :Signature) -> (done :Bool, reason :Text);
}

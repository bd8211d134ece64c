@0x88ecd8699b01b03f;
# Operator approval: requests, signatures and the cycle leases they mint. Served only by
# `cell.approval`, the one process that holds CellCommand.

using Common = import "/common.capnp";
using Safety = import "/safety.capnp";
using Cell = import "/cell.capnp";

enum ApprovalAction {
  # What can be asked for.
  runProgram @0;
  # Select a program and run up to N cycles of it.
  resumeAfterTrip @1;
  # Select and start again after a safety trip aborted the program (the same commands).
  faultReset @2;
  # Reset the robot controller's fault (FAULT_RESET), never a safety stop.
  driveEnable @3;
  # Bring one drive (parameter `drive`) to CiA 402 Operation enabled.
  driveDisable @4;
  # Take one drive (parameter `drive`) out of Operation enabled.
  driveFaultReset @5;
  # Reset one drive's 402 fault or lost heartbeat (parameter `drive`).
}

struct RequestParameter {
  # One thing an action needs besides the program, e.g. key `drive`, value `conveyor`.
  key @0 :Text;
  value @1 :Text;
}

enum ApprovalState {
  # Where a request stands. Only `approved` can be executed, and only once.
  pending @0;
  approved @1;
  rejected @2;
  expired @3;
  cancelled @4;
  executed @5;
  # Its lease ran and ended; `reason` says how (cycle limit, finished, tripped).
  failed @6;
  # The commands failed, or a restart interrupted it; a new request is needed.
  executing @7;
  # Written durably before the first command is sent.
}

struct ApprovalRequest {
  # What a requester asks to be approved.
  action @0 :ApprovalAction;
  jobOrderId @1 :Text;
  program @2 :UInt16;
  runs @3 :UInt32;
  # Cycles asked for; at least 1.
  requester @4 :Common.Actor;
  # `person` must be a known user whose role may ask.
  via @5 :Text;
  # `web`, `mes` or `cli`.
  parameters @6 :List(RequestParameter);
  # `drive` = the drive's name for the drive actions; empty for the others.
}

struct ApprovalRecord {
  # A request as the approval service keeps it.
  id @0 :Text;
  request @1 :ApprovalRequest;
  state @2 :ApprovalState;
  requestedAtNs @3 :Int64;
  # Wall-clock ns since the Unix epoch, as are all `AtNs` fields here.
  expiresAtNs @4 :Int64;
  safetyThen @5 :Safety.SafetySnapshot;
  # The safety snapshot the approval service saw when the request arrived.
  robotModeThen @6 :Cell.RobotMode;
  decidedBy @7 :Text;
  decidedAtNs @8 :Int64;
  meaning @9 :Text;
  # `approve` or `reject`, as signed.
  comment @10 :Text;
  reason @11 :Text;
  # Why it expired, failed or was cancelled, or how its execution ended.
  decidedTerminal @12 :Text;
}

struct Signature {
  # A person's signature, verified by the approval service itself.
  username @0 :Text;
  password @1 :Text;
  # Re-entered at signing; never stored.
  meaning @2 :Text;
  # `approve` or `reject`.
  comment @3 :Text;
  # Required to reject.
  terminal @4 :Text;
}

struct Decision {
  # The outcome of a signing attempt.
  accepted @0 :Bool;
  reason @1 :Text;
  # Why a signature was refused (wrong password, four-eyes, expired, role, unsafe, ...).
  record @2 :ApprovalRecord;
  # The request as it stands after the attempt; unset when there is no such request.
}

struct LeaseState {
  # Whether a cycle lease still grants anything, and why not.
  alive @0 :Bool;
  reason @1 :Text;
  cyclesAllowed @2 :UInt32;
  expiresAtNs @3 :Int64;
  cyclesDone @4 :UInt32;
  started @5 :Bool;
  # `run` has been called and its commands sent.
  leaseId @6 :Text;
  approvalId @7 :Text;
}

interface CycleLease {
  # Holding this cap grants authority to select the approved program and run it for at most
  # the approved number of cycles, once, until it expires or is revoked. It grants no other
  # program, no second run and no command after it dies. It dies on a safety trip, a mode
  # change, expiry, revocation, the cycle limit, or 3 s without `keepAlive`; the approval
  # service then stops the cycle itself.
  run @0 () -> (result :Cell.CommandResult);
  # Select the program and start it. At most once per lease.
  hold @1 () -> (result :Cell.CommandResult);
  resume @2 () -> (result :Cell.CommandResult);
  # Only after a run and while the lease lives.
  finish @3 () -> (result :Cell.CommandResult);
  # Stop the cycle and end the lease. Allowed on a dead lease too.
  keepAlive @4 () -> (alive :Bool);
  # Call at least every second; false once the lease is dead.
  state @5 () -> (state :LeaseState);
}

interface ApprovalTicket {
  # Holding this cap lets a requester follow one request; dropping it does not cancel it.
  status @0 () -> (record :ApprovalRecord);
  lease @1 () -> (granted :Bool, reason :Text, lease :CycleLease);
  # Wait until the request is decided; a lease when approved, the reason otherwise.
  cancel @2 () -> ();
  # Withdraw the request while it is pending or approved but not yet run.
}

interface ApprovalRequests {
  # Holding this cap grants authority to ask for approval and follow one's requests; it grants
  # no way to approve, and nothing runs before a person signs.
  ask @0 (request :ApprovalRequest)
      -> (accepted :Bool, reason :Text, approvalId :Text, ticket :ApprovalTicket);
  ticket @1 (approvalId :Text) -> (found :Bool, ticket :ApprovalTicket);
  # A fresh ticket for a request asked earlier (e.g. after a restart of the holder).
}

struct LeaseInfo {
  # A cycle lease in force, as the desk lists it.
  id @0 :Text;
  approvalId @1 :Text;
  program @2 :UInt16;
  cyclesAllowed @3 :UInt32;
  expiresAtNs @4 :Int64;
  holder @5 :Text;
  approver @6 :Text;
  cyclesDone @7 :UInt32;
  started @8 :Bool;
  held @9 :Bool;
  # The cycle is held through this lease: its lifetime does not run meanwhile, and
  # `expiresAtNs` moves on by the time held.
}

interface ApprovalDesk {
  # Holding this cap grants authority to read requests and to sign them, or revoke leases, as
  # the person whose credentials come with each signature; the service verifies the password
  # and the role itself. It grants no command to the cell and no way to ask.
  pending @0 () -> (requests :List(ApprovalRecord), safetyNow :Safety.SafetySnapshot);
  # Requests waiting for a signature, and the safety state the service sees now.
  get @1 (approvalId :Text) -> (found :Bool, record :ApprovalRecord);
  history @2 (limit :UInt32) -> (records :List(ApprovalRecord));
  # The newest requests in any state, newest first.
  sign @3 (approvalId :Text, signature :Signature) -> (decision :Decision);
  leases @4 () -> (leases :List(LeaseInfo));
  revokeLease @5 (leaseId :Text, signature :Signature) -> (done :Bool, reason :Text);
  # A supervisor, an admin or the lease's approver may revoke; it stops the cycle.
}

interface ApprovalRequestsMinter {
  # Holding this cap grants authority to mint an ApprovalRequests bound to any service name. Only
  # the launcher holds it (one per holder): the approval service takes the relaying service and
  # `via` from the binding, never from the request.
  forHolder @0 (holder :Text) -> (cap :ApprovalRequests);
}

interface ApprovalDeskMinter {
  # Holding this cap grants authority to mint an ApprovalDesk bound to any service name. Only
  # the launcher holds it (one per holder): signatures are recorded as made through that service.
  forHolder @0 (holder :Text) -> (cap :ApprovalDesk);
}

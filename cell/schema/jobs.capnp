@0xcad3c439badd1f0c;
# ISA-95 job orders (OPC 10031-4, as used by Machinery Job Management OPC 40001-3).

using Common = import "/common.capnp";

enum JobState {
  # The six ISA-95 job order states; the ordinals are the spec's StateNumber minus one.
  notAllowedToStart @0;
  allowedToStart @1;
  running @2;
  interrupted @3;
  ended @4;
  aborted @5;
}

enum JobSubstate {
  # Substates: AllowedToStart carries waiting/ready, Interrupted carries held/suspended.
  none @0;
  # The state has no substate (NotAllowedToStart, Running, Ended, Aborted).
  waiting @1;
  # Waiting for its turn, for safety to be ok, or for an operator's approval.
  ready @2;
  # Approved, about to run.
  held @3;
  # Paused by an operator or the MES; the approved cycle lease still stands.
  suspended @4;
  # Stopped by a safety trip or a lost lease; resuming needs a fresh approval.
}

enum JobResult {
  # How a job ended (Machinery Jobs JobResult).
  unknown @0;
  # Not ended, or ended without a verdict.
  successful @1;
  # Every planned run was completed.
  unsuccessful @2;
  # Stopped before all runs were done, or aborted.
}

struct Parameter {
  # A free job order parameter (ISA-95 ISA95ParameterDataType, value as text).
  key @0 :Text;
  value @1 :Text;
  unitOfMeasure @2 :Text;
}

struct JobOrder {
  # What the MES or an operator asks the cell to do. The jobs service validates every field and
  # names the one it refuses.
  jobOrderId @0 :Text;
  # Unique among the job orders the cell holds; 1..64 printable characters.
  program @1 :UInt16;
  # The robot program number (WorkMasterID); must be one the cell knows.
  runsPlanned @2 :UInt32;
  # Cycles to run (Machinery Jobs RunsPlanned), 1..100000.
  priority @3 :Int16;
  # Higher runs first (ISA-95 Priority).
  startTimeNs @4 :Int64;
  # Earliest start, wall-clock ns; 0 for none.
  endTimeNs @5 :Int64;
  # Latest end, wall-clock ns; 0 for none. A job whose window has closed is not started.
  jobName @6 :Text;
  # For people (Machinery Jobs JobName); at most 200 characters.
  parameters @7 :List(Parameter);
  # At most 32, keys unique.
}

struct StateChange {
  # One entry of a job's history: a state change, or a note in the same state (an approval
  # asked for, a resume requested).
  atNs @0 :Int64;
  # Wall-clock ns.
  state @1 :JobState;
  substate @2 :JobSubstate;
  reason @3 :Text;
  actor @4 :Common.Actor;
  # Who asked for it; the service `jobs` with no person for the cell's own moves.
}

struct JobStatus {
  # A job order with its state, its results so far and its history.
  order @0 :JobOrder;
  state @1 :JobState;
  substate @2 :JobSubstate;
  runsCompleted @3 :UInt32;
  # Cycles counted from the cell status, across every program run of this job.
  partsGood @4 :UInt32;
  partsBad @5 :UInt32;
  result @6 :JobResult;
  startedAtNs @7 :Int64;
  # When it first went Running, wall-clock ns; 0 if it never ran.
  endedAtNs @8 :Int64;
  # When it went Ended or Aborted, wall-clock ns; 0 until then.
  history @9 :List(StateChange);
  approvalId @10 :Text;
  # The approval request of its current or last start or resume; empty if none was asked.
  removed @11 :Bool;
  # Taken off the job order list by Cancel or Clear; kept for results and audit.
}

enum Refusal {
  # Why a transition was refused; maps onto the ISA-95 ReturnStatus bits.
  none @0;
  # Carried out.
  unknownJobOrderId @1;
  invalidState @2;
  # The transition is not allowed in the job's current state.
  unableToAccept @3;
  # The cell cannot take the order (a duplicate id, a full list, a store that cannot write).
  invalidRequest @4;
  # A field of the request is invalid; `fieldName` says which.
}

struct TransitionResult {
  # The answer to a job transition.
  refusal @0 :Refusal;
  detail @1 :Text;
  # In words: what was done, or why not, naming the state when that is the reason.
  fieldName @2 :Text;
  # The refused field of the request (`program`, `parameters[2].key`, ...); empty if none.
}

enum Transition {
  # The ISA-95 JobOrderControl methods.
  store @0;
  storeAndStart @1;
  update @2;
  start @3;
  revokeStart @4;
  pause @5;
  resume @6;
  stop @7;
  abort @8;
  cancel @9;
  clear @10;
}

interface JobSink {
  # Holding this cap lets its holder push job changes to the sink's owner; nothing else.
  push @0 (job :JobStatus) -> ();
  # One job as it is after a change (removed ones included, with `removed` set).
}

interface JobOrders {
  # Holding this cap grants authority to submit and steer job orders on behalf of the actor
  # named in each call. It grants no direct command to the cell: starting or resuming a job only
  # asks for an operator's approval; stopping goes through the cell's normal Stop.
  submit @0 (actor :Common.Actor, order :JobOrder, start :Bool) -> (result :TransitionResult);
  # Store (start=false) or StoreAndStart (start=true).
  update @1 (actor :Common.Actor, order :JobOrder) -> (result :TransitionResult);
  # Replace a job order that has not started, by its id.
  control @2 (actor :Common.Actor, jobOrderId :Text, transition :Transition, reason :Text)
      -> (result :TransitionResult);
  # Every other transition (start, revokeStart, pause, resume, stop, abort, cancel, clear).
  list @3 () -> (jobs :List(JobStatus));
  # The job order list (removed jobs excluded), in the order they were stored.
  get @4 (jobOrderId :Text) -> (found :Bool, job :JobStatus);
  # One job of the list; found=false for an unknown or removed one.
  subscribe @5 (sink :JobSink) -> (subscription :Common.Subscription);
  # Push every later change, in order, until the subscription is cancelled or dropped. A sink
  # that falls far behind is cut off (the subscription ends); list again to catch up.
  cellStopped @6 (actor :Common.Actor, reason :Text) -> (result :TransitionResult);
  # The cell was stopped from outside the jobs service (the console's cell Stop, sent through
  # the holder's own Stop): a job that was running or held is no longer moving, and resuming it
  # needs a fresh approval. Tells the jobs service what happened; commands nothing.
  requestFaultReset @7 (actor :Common.Actor) -> (result :TransitionResult, approvalId :Text);
  # Ask for a robot fault reset (FAULT_RESET: the robot controller's fault only, never a safety
  # reset) on the actor's behalf. Only asks: the approval service executes it once a second
  # person has signed. `approvalId` names the request when it was accepted.
  requestDriveAction @8 (actor :Common.Actor, action :Text, drive :Text)
      -> (result :TransitionResult, approvalId :Text);
  # Ask for a drive command (`action`: enable, disable or fault_reset) on one drive of the cell
  # (`drive`: its name in `[canopen] nodes`) on the actor's behalf. Only asks: the approval
  # service executes it once a person has signed. An unknown action or drive is refused
  # (invalidRequest, naming the field). `approvalId` names the request when it was accepted.
}

interface JobResults {
  # Holding this cap grants authority to read job results; nothing else.
  results @0 (jobOrderId :Text) -> (found :Bool, job :JobStatus);
  # One job's results, removed (cleared) ones included; an empty id finds none.
  ended @1 (sinceNs :Int64) -> (jobs :List(JobStatus));
  # Jobs that ended or were aborted at or after the given wall-clock time, oldest first.
}

interface JobOrdersMinter {
  # Holding this cap grants authority to mint a JobOrders bound to any service name. Only the
  # launcher holds it: it mints one per holder of the authority table, so the jobs service knows
  # which service relays each call from the grant, never from `Actor.service`.
  forHolder @0 (holder :Text) -> (cap :JobOrders);
}

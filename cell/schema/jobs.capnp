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
  waiting @1;
  # Waiting for an operator's approval.
  ready @2;
  # Approved, about to run.
  held @3;
  # Paused by an operator or the MES.
  suspended @4;
  # Stopped by a safety trip; resuming needs a fresh approval.
}

enum JobResult {
  unknown @0;
  successful @1;
  unsuccessful @2;
}

struct Parameter {
  # A free job order parameter (ISA-95 ISA95ParameterDataType, value as text).
  key @0 :Text;
  value @1 :Text;
  unitOfMeasure @2 :Text;
}

struct JobOrder {
  # What the MES or an operator asks the cell to do.
  jobOrderId @0 :Text;
  program @1 :UInt16;
  # The robot program number (WorkMasterID); must be one the cell knows.
  runsPlanned @2 :UInt32;
  priority @3 :Int16;
  startTimeNs @4 :Int64;
  # Earliest start, wall-clock ns; 0 for none.
  endTimeNs @5 :Int64;
  # Latest end, wall-clock ns; 0 for none.
  jobName @6 :Text;
  parameters @7 :List(Parameter);
}

struct StateChange {
  # One entry of a job's history.
  atNs @0 :Int64;
  state @1 :JobState;
  substate @2 :JobSubstate;
  reason @3 :Text;
  actor @4 :Common.Actor;
}

struct JobStatus {
  # A job order with its state and results.
  order @0 :JobOrder;
  state @1 :JobState;
  substate @2 :JobSubstate;
  runsCompleted @3 :UInt32;
  partsGood @4 :UInt32;
  partsBad @5 :UInt32;
  result @6 :JobResult;
  startedAtNs @7 :Int64;
  endedAtNs @8 :Int64;
  history @9 :List(StateChange);
}

enum Refusal {
  # Why a transition was refused; maps onto the ISA-95 ReturnStatus bits.
  none @0;
  unknownJobOrderId @1;
  invalidState @2;
  unableToAccept @3;
  invalidRequest @4;
}

struct TransitionResult {
  refusal @0 :Refusal;
  detail @1 :Text;
  # Names the field or the state that made it fail.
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
}

interface JobOrders {
  # Holding this cap grants authority to submit and steer job orders on behalf of the actor
  # named in each call. It grants no direct command to the cell: starting a job only asks for
  # an operator's approval.
  submit @0 (actor :Common.Actor, order :JobOrder, start :Bool) -> (result :TransitionResult);
  # Store (start=false) or StoreAndStart (start=true).
  update @1 (actor :Common.Actor, order :JobOrder) -> (result :TransitionResult);
  control @2 (actor :Common.Actor, jobOrderId :Text, transition :Transition, reason :Text)
      -> (result :TransitionResult);
  # Every other transition (start, revokeStart, pause, resume, stop, abort, cancel, clear).
  list @3 () -> (jobs :List(JobStatus));
  get @4 (jobOrderId :Text) -> (found :Bool, job :JobStatus);
  subscribe @5 (sink :JobSink) -> (subscription :Common.Subscription);
}

interface JobResults {
  # Holding this cap grants authority to read job results; nothing else.
  results @0 (jobOrderId :Text) -> (found :Bool, job :JobStatus);
  # One job's results; an empty id lists none.
  ended @1 (sinceNs :Int64) -> (jobs :List(JobStatus));
  # Jobs that ended or were aborted since the given wall-clock time.
}

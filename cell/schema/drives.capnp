@0xd0805b76ee173471;
# CANopen CiA 402 drives (conveyor, gripper).

using Common = import "/common.capnp";
using Cell = import "/cell.capnp";

struct DriveSnapshot {
  # One drive as the CANopen gateway sees it.
  name @0 :Text;
  nodeId @1 :UInt8;
  nmtState @2 :Text;
  cia402State @3 :Text;
  heartbeatFresh @4 :Bool;
  emcyCode @5 :UInt16;
  # The last active EMCY error code; 0 when none.
  ageMs @6 :UInt32;
}

interface DriveSink {
  # Holding this cap lets its holder push drive changes to the sink's owner; nothing else.
  push @0 (drive :DriveSnapshot) -> ();
}

interface DriveStatus {
  # Holding this cap grants authority to read drive state; no command.
  current @0 () -> (drives :List(DriveSnapshot));
  subscribe @1 (sink :DriveSink) -> (subscription :Common.Subscription);
}

interface DriveCommand {
  # Holding this cap grants authority to enable, disable and fault-reset drives, each with a
  # CommandFrame checked at execution. Only the approval service holds it.
  enable @0 (frame :Cell.CommandFrame, name :Text) -> (result :Cell.CommandResult);
  disable @1 (frame :Cell.CommandFrame, name :Text) -> (result :Cell.CommandResult);
  faultReset @2 (frame :Cell.CommandFrame, name :Text) -> (result :Cell.CommandResult);
}

@0xd0805b76ee173471;
# CANopen CiA 402 drives (conveyor, gripper), as `gateways.canopen` supervises them.

using Common = import "/common.capnp";
using Cell = import "/cell.capnp";

struct DriveSnapshot {
  # One drive as the CANopen gateway sees it.
  name @0 :Text;
  # The drive's name in the config (`[canopen] nodes`), e.g. `conveyor`.
  nodeId @1 :UInt8;
  nmtState @2 :Text;
  # The NMT state from its last heartbeat or boot-up: `unknown`, `initialising`, `stopped`,
  # `pre-operational`, `operational`.
  cia402State @3 :Text;
  # The CiA 402 state decoded from the statusword, in words (`operation enabled`, `fault`,
  # `switch on disabled`, ...); `unknown` when no statusword has been read.
  heartbeatFresh @4 :Bool;
  # A heartbeat arrived within the consumer timeout (`[canopen] heartbeat_timeout_ms`).
  emcyCode @5 :UInt16;
  # The last EMCY error code received; 0 when none ever was (see `emcyActive`).
  ageMs @6 :UInt32;
  # Age of the last heartbeat at `DriveBoard.checkedAtMonoNs`; 0xFFFFFFFF when none was heard.
  present @7 :Bool;
  # The node answered at boot (SDO) or has sent anything since; false: missing.
  statusword @8 :UInt16;
  # 0x6041 as last received (TPDO or SDO).
  emcyText @9 :Text;
  # The last EMCY code in words (CiA 301 / CiA 402 error code classes); empty when none.
  emcyErrorRegister @10 :UInt8;
  # 0x1001 as the last EMCY carried it.
  emcyAtNs @11 :Int64;
  # Wall-clock time the last EMCY arrived, ns since the Unix epoch; 0 when none.
  emcyActive @12 :Bool;
  # The last EMCY reported an error that no "error reset" EMCY (code 0) has cleared since.
  heartbeatLost @13 :Bool;
  # Latched: the heartbeat stopped once and no approved fault reset has re-admitted the drive.
  detail @14 :Text;
  # One sentence for the log and the operator (why it is missing, what the gateway retries).
}

struct DriveBoard {
  # Every configured drive at one moment: what the gateway pushes and what `current` answers.
  revision @0 :UInt64;
  # +1 on every change of any drive's fields except the ages.
  drives @1 :List(DriveSnapshot);
  # One per `[canopen] nodes` entry, in config order.
  busUp @2 :Bool;
  # The gateway has a working connection to the CAN interface.
  source @3 :Text;
  # Which bus (`socketcand://127.0.0.1:29536/can0`, `socketcan:can0`).
  checkedAtMonoNs @4 :Int64;
  # CLOCK_MONOTONIC when the gateway last stood behind this board; it sends the board again four
  # times within the data-age limit (every 125 ms at the 500 ms default, never more often than
  # every 100 ms) with this moved on, and a consumer treats one older than its data-age limit as
  # unknown (every drive not ok). 0 when never checked.
  detail @5 :Text;
}

interface DriveSink {
  # Holding this cap lets its holder push drive boards to the sink's owner; nothing else.
  push @0 (board :DriveBoard) -> ();
  # Called on every change and, between changes, with the same revision and a newer check time
  # four times within the data-age limit.
}

interface DriveStatus {
  # Holding this cap grants authority to read drive state and to be told when it changes; it
  # grants no command.
  current @0 () -> (board :DriveBoard);
  subscribe @1 (sink :DriveSink) -> (subscription :Common.Subscription);
}

interface DriveCommand {
  # Holding this cap grants authority to enable, disable and fault-reset drives, each with a
  # CommandFrame checked at execution (safety ok, the cell not in motion, the drive in a state
  # that allows it). Only the approval service holds it. `disable` is never refused for the
  # frame's age or sequence: switching off is always allowed.
  enable @0 (frame :Cell.CommandFrame, name :Text) -> (result :Cell.CommandResult);
  disable @1 (frame :Cell.CommandFrame, name :Text) -> (result :Cell.CommandResult);
  faultReset @2 (frame :Cell.CommandFrame, name :Text) -> (result :Cell.CommandResult);
  # Clears a 402 fault (controlword bit 7) and re-admits a drive whose heartbeat was lost.
}

@0xd525d61e3cb315fe;
# Cell (robot, conveyor, gripper) status and the commands that can move it.

using Common = import "/common.capnp";
using Safety = import "/safety.capnp";

enum RobotMode {
  # Register ROBOT_MODE.
  disconnected @0;
  powerOff @1;
  idle @2;
  running @3;
  held @4;
  fault @5;
  safetyStop @6;
  manual @7;
}

struct CellStatusSnapshot {
  # One reading of the cell's non-safety status, from one PLC poll.
  revision @0 :UInt64;
  # +1 on every change of any field except ageMs.
  linkUp @1 :Bool;
  linkSinceNs @2 :Int64;
  # Wall-clock time the link last went up or down.
  plcState @3 :UInt16;
  # 0 boot, 1 stop, 2 run, 3 fault.
  robotMode @4 :RobotMode;
  cmdEnabled @5 :Bool;
  sysReady @6 :Bool;
  programRunning @7 :Bool;
  programPaused @8 :Bool;
  held @9 :Bool;
  faulted @10 :Bool;
  atHome @11 :Bool;
  motorsOn @12 :Bool;
  activeProgram @13 :UInt16;
  cycleCount @14 :UInt32;
  cycleTimeMs @15 :UInt32;
  robotFaultCode @16 :UInt16;
  gripperState @17 :UInt16;
  conveyorState @18 :UInt16;
  partSensors @19 :UInt16;
  partsGood @20 :UInt32;
  partsBad @21 :UInt32;
  commWatchdogOk @22 :Bool;
  # The PLC sees the supervisor's heartbeat.
  ageMs @23 :UInt32;
  progSelStatus @24 :UInt16;
  # 0 idle, 1 accepted, 2 rejected-invalid, 3 rejected-not-ready, 4 busy.
  takenAtNs @25 :Int64;
  readAtMonoNs @26 :Int64;
  # CLOCK_MONOTONIC when the read behind these fields was sent; 0 when never read. It moves only
  # when a field changes, so a status read after a command is evidence of what it did.
  known @27 :Bool;
  # The fields come from a trusted PLC image. False when the link is down, the PLC refuses the
  # read or the image is corrupt: every field then reads as unknown, and `linkUp` says whether
  # the PLC still answers.
  stopUndelivered @28 :Bool;
  # A stop could not be written to the PLC (no link) and nothing has shown the robot stopped
  # since: stop the cell at its own panel.
}

interface CellStatusSink {
  # Holding this cap lets its holder push cell status into the sink's owner; nothing else.
  push @0 (status :CellStatusSnapshot) -> ();
}

interface CellStatus {
  # Holding this cap grants authority to read the cell's status and be told of changes; it
  # grants no command.
  current @0 () -> (status :CellStatusSnapshot);
  subscribe @1 (sink :CellStatusSink) -> (subscription :Common.Subscription);
  # Push the current status now and every change after; dropping the handle ends it.
}

struct SpeedLimits {
  # Limits a command runs under.
  speedOverridePct @0 :UInt8 = 100;
  # Written to SPEED_OVERRIDE_PCT; the PLC clamps it again.
}

struct CommandFrame {
  # Carried by every command that can move something; the gateway checks it at execution time.
  seq @0 :UInt64;
  # Per source, strictly increasing; a frame with a seq at or below the last seen is a replay.
  issuedNs @1 :Int64;
  # CLOCK_MONOTONIC at the issuer when the decision was made (same host).
  deadlineNs @2 :Int64;
  # CLOCK_MONOTONIC after which the command must not run.
  mode @3 :Safety.CellMode;
  # The cell mode the issuer expects; any other mode rejects the frame.
  source @4 :Common.Actor;
  approvalId @5 :Text;
  # The approval that authorised this command; empty for stops.
  safetyRevision @6 :UInt64;
  # The safety snapshot revision the decision was made on.
  limits @7 :SpeedLimits;
}

enum CommandOutcome {
  # What became of a command. Everything but `accepted` means nothing was written to the PLC
  # unless the detail says the PLC itself refused it.
  accepted @0;
  rejectedLate @1;
  rejectedReplayed @2;
  rejectedStaleSafety @3;
  # Made on a safety revision older than the current one while safety degraded in between.
  rejectedWrongMode @4;
  rejectedUnsafe @5;
  # Safety is not ok now.
  rejectedNotReady @6;
  # The robot is not in a state that allows it (not remote, not ready, running, ...).
  refusedByPlc @7;
  # The PLC answered CMD_RESULT != 0 or rejected the program selection.
  linkDown @8;
  ackTimeout @9;
  # Written, but the PLC did not acknowledge in time; the gateway does not retry.
  invalid @10;
  # Malformed request (unknown program number, zero seq, ...).
  rejectedAuditUnavailable @11;
  # The ledger could not record the command, so it was not executed (fail closed).
}

struct CommandResult {
  # The answer to a command.
  outcome @0 :CommandOutcome;
  detail @1 :Text;
  # One sentence for the log and the operator.
  plcResult @2 :UInt16;
  # CMD_RESULT as read back, when the PLC answered.
  modbusExceptionCode @3 :UInt8;
  # The Modbus exception code when the PLC refused the write; 0 otherwise.
  ledgerSeq @4 :UInt64;
  # The audit ledger entry that records this command.
}

interface CellCommand {
  # Holding this cap grants authority to command the cell PLC: program selection, start, hold,
  # resume, stop, home and robot fault reset, each checked against the current safety snapshot
  # and its CommandFrame at execution time. It grants no safety reset, muting or override (the
  # register map has none). Only the approval service holds it in production.
  selectProgram @0 (frame :CommandFrame, program :UInt16) -> (result :CommandResult);
  start @1 (frame :CommandFrame) -> (result :CommandResult);
  # Start the selected program; the gateway waits for ROBOT_MODE running.
  hold @2 (frame :CommandFrame) -> (result :CommandResult);
  resume @3 (frame :CommandFrame) -> (result :CommandResult);
  stop @4 (frame :CommandFrame) -> (result :CommandResult);
  home @5 (frame :CommandFrame) -> (result :CommandResult);
  faultReset @6 (frame :CommandFrame) -> (result :CommandResult);
  # Robot faults only; never safety.
}

interface Stop {
  # Holding this cap grants authority to ask for a normal cycle stop (not an e-stop). It never
  # waits for approval, is idempotent, and grants nothing else.
  stop @0 (source :Common.Actor, reason :Text) -> (result :CommandResult);
}

interface StopMinter {
  # Holding this cap grants authority to mint a Stop bound to any service name. Only the launcher
  # holds it (one per holder): a stop is recorded as asked by the holder it was minted for.
  forHolder @0 (holder :Text) -> (cap :Stop);
}

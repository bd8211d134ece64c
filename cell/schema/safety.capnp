@0xf001062c9c156b9c;
# Safety state as read from the PLC. Read-only by design: there is no setter for any of it.

using Common = import "/common.capnp";

enum CellMode {
  # The operating mode reported by the safety controller (the mode selector switch).
  unknown @0;
  auto @1;
  t1 @2;
  t2 @3;
}

enum StopCause {
  # The cause the PLC reports for its last safety stop (register STOP_CAUSE).
  none @0;
  estop @1;
  guard @2;
  lightCurtain @3;
  safetyPlcFault @4;
  comms @5;
  unknown @6;
}

struct SafetySnapshot {
  # One reading of the safety state, derived by `gateways.plc` from one PLC poll.
  revision @0 :UInt64;
  # +1 on every change of any other field except ageMs; consumers order snapshots by it.
  ok @1 :Bool;
  # True only when every required condition holds; unknown is unsafe.
  reasons @2 :List(Text);
  # Every missing condition by name (e.g. `estop`, `link_down`, `plc_heartbeat_stale`).
  stopCause @3 :StopCause;
  mode @4 :CellMode;
  ageMs @5 :UInt32;
  # Age of the PLC data the snapshot was made from, at `checkedAtMonoNs`.
  source @6 :Text;
  # Which link produced it (`modbus://127.0.0.1:5020`, `opcua://...`).
  takenAtNs @7 :Int64;
  # Wall-clock time of the poll, ns since the Unix epoch.
  eventCounter @8 :UInt16;
  # The PLC's SAFETY_EVENT_COUNTER, so a consumer sees transitions missed between polls.
  linkUp @9 :Bool;
  # Whether the gateway currently has a working link to the PLC.
  checkedAtMonoNs @10 :Int64;
  # CLOCK_MONOTONIC (one clock for the whole host) when the gateway last stood behind this
  # snapshot. It sends the snapshot again after every poll (and every poll period while a read
  # hangs) with this moved on; a consumer treats one older than the data-age limit as SAFETY
  # UNKNOWN. `ageMs` is the age of the PLC data at that moment. 0 when never checked.
  detail @11 :Text;
  # Specifics the reasons cannot carry, in words (the Modbus exception code); may be empty.
}

interface SafetySink {
  # Holding this cap lets its holder push safety snapshots into the sink's owner; it is handed by
  # a subscriber to `SafetyState.subscribe` and grants nothing else.
  push @0 (snapshot :SafetySnapshot) -> ();
  # Called after every poll, in revision order: on a change with the new revision, otherwise
  # with the same revision and a newer `checkedAtMonoNs`, so silence means the stream is lost.
}

interface SafetyState {
  # Holding this cap grants authority to read the cell's safety state and to be told when it
  # changes; it grants no way to change, reset, mute or override it.
  current @0 () -> (snapshot :SafetySnapshot);
  # The latest snapshot.
  subscribe @1 (sink :SafetySink) -> (subscription :Common.Subscription);
  # Push the current snapshot now and again after every poll; dropping the handle ends it.
}

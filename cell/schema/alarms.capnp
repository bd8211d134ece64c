@0xed80f218839d11d9;
# Alarms on the ISA-18.2 / IEC 62682 model.

using Common = import "/common.capnp";

enum AlarmPriority {
  low @0;
  medium @1;
  high @2;
  critical @3;
}

enum AlarmState {
  normal @0;
  unackActive @1;
  ackActive @2;
  returnedUnack @3;
}

struct Alarm {
  # One alarm point as an operator sees it.
  key @0 :Text;
  text @1 :Text;
  priority @2 :AlarmPriority;
  state @3 :AlarmState;
  latched @4 :Bool;
  shelved @5 :Bool;
  suppressed @6 :Bool;
  outOfService @7 :Bool;
  firstOut @8 :Bool;
  chattering @9 :Bool;
  silenced @10 :Bool;
  sinceNs @11 :Int64;
  action @12 :Text;
  # What the operator should do.
}

struct JournalEntry {
  atNs @0 :Int64;
  key @1 :Text;
  state @2 :AlarmState;
  event @3 :Text;
  value @4 :Text;
  person @5 :Text;
  comment @6 :Text;
}

struct JournalQuery {
  fromNs @0 :Int64;
  toNs @1 :Int64;
  key @2 :Text;
  priority @3 :Text;
  limit @4 :UInt32 = 1000;
}

struct Kpis {
  alarmsPer10Min @0 :Float64;
  floodTimePct @1 :Float64;
  chattering @2 :UInt32;
  stale @3 :UInt32;
  ackLatencyMedianS @4 :Float64;
  ackLatencyP95S @5 :Float64;
}

interface AlarmSink {
  # Holding this cap lets its holder push alarm changes to the sink's owner; nothing else.
  push @0 (alarm :Alarm) -> ();
}

interface AlarmView {
  # Holding this cap grants authority to read alarms, the journal and the KPIs; no action.
  active @0 () -> (alarms :List(Alarm));
  journal @1 (query :JournalQuery) -> (entries :List(JournalEntry));
  kpis @2 () -> (kpis :Kpis);
  subscribe @3 (sink :AlarmSink) -> (subscription :Common.Subscription);
}

enum AlarmActionKind {
  ack @0;
  silence @1;
  shelve @2;
  unshelve @3;
  reset @4;
  outOfService @5;
  returnToService @6;
}

interface AlarmActions {
  # Holding this cap grants authority to act on alarms on behalf of the named actor, whose role
  # the alarm service checks; it grants no command to the cell.
  act @0 (key :Text, action :AlarmActionKind, actor :Common.Actor, comment :Text,
          durationS :UInt32) -> (done :Bool, reason :Text);
}

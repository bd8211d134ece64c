@0xed80f218839d11d9;
# Alarms on the ISA-18.2 / IEC 62682 model (as mirrored by OPC UA Part 9).

using Common = import "/common.capnp";

enum AlarmPriority {
  # How urgently an operator must respond, by consequence and time to respond.
  low @0;
  medium @1;
  high @2;
  critical @3;
}

enum AlarmState {
  # The ISA-18.2 core states; shelving, suppression and out of service are overlays on top.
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
  # Latched and still waiting for a reset.
  shelved @5 :Bool;
  suppressed @6 :Bool;
  # Suppressed by design (the cell mode makes the condition expected).
  outOfService @7 :Bool;
  firstOut @8 :Bool;
  # The first alarm of a trip cascade: the likely root cause.
  chattering @9 :Bool;
  # Its condition came and went three or more times in the last minute.
  silenced @10 :Bool;
  sinceNs @11 :Int64;
  # Wall time (ns since the epoch) it became active, or entered its current state.
  action @12 :Text;
  # What the operator should do.
  shelvedUntilNs @13 :Int64;
  # Wall time a timed shelve ends; 0 for a one-shot shelve or when not shelved.
}

struct JournalEntry {
  # One transition of one alarm point, as the journal keeps it.
  atNs @0 :Int64;
  # Wall time, ns since the epoch.
  key @1 :Text;
  state @2 :AlarmState;
  # The state after the transition.
  event @3 :Text;
  # activate, clear, ack, silence, shelve, unshelve, shelveExpired, reset, suppress, ...
  value @4 :Text;
  person @5 :Text;
  comment @6 :Text;
  priority @7 :AlarmPriority;
}

struct JournalQuery {
  # A search of the journal; empty text and zero times mean "any".
  fromNs @0 :Int64;
  toNs @1 :Int64;
  key @2 :Text;
  priority @3 :Text;
  limit @4 :UInt32 = 1000;
  state @5 :Text;
}

struct KeyCount {
  # How often one alarm (or one priority) went active.
  key @0 :Text;
  count @1 :UInt32;
}

struct Kpis {
  # Alarm-system performance over a window (EEMUA 191 / ISA-18.2 figures).
  alarmsPer10Min @0 :Float64;
  floodTimePct @1 :Float64;
  # Share of the window with 10 or more activations in the 10 minutes before.
  chattering @2 :UInt32;
  # Alarm points that chattered (3 or more activations in 60 s) in the window.
  stale @3 :UInt32;
  # Alarms active for more than 24 h at the end of the window.
  ackLatencyMedianS @4 :Float64;
  ackLatencyP95S @5 :Float64;
  activations @6 :UInt32;
  windowS @7 :Float64;
  floodTimeS @8 :Float64;
  topTen @9 :List(KeyCount);
  priorityDistribution @10 :List(KeyCount);
  acks @11 :UInt32;
}

interface AlarmSink {
  # Holding this cap lets its holder push alarm lists to the sink's owner; nothing else.
  push @0 (alarms :List(Alarm)) -> ();
  # The whole current alarm list, after each change (latest value: a slow sink skips lists).
}

interface AlarmView {
  # Holding this cap grants authority to read alarms, the journal and the KPIs; no action.
  active @0 () -> (alarms :List(Alarm));
  # Every alarm not in Normal, and every shelved or out-of-service one.
  journal @1 (query :JournalQuery) -> (entries :List(JournalEntry));
  kpis @2 (fromNs :Int64, toNs :Int64) -> (kpis :Kpis);
  # Over [fromNs, toNs]; zeros mean the last 24 h.
  subscribe @3 (sink :AlarmSink) -> (subscription :Common.Subscription);
}

enum AlarmActionKind {
  # Each a separate, audited operator action.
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
          durationS :UInt32, roles :List(Text), sessionToken :Text)
      -> (done :Bool, reason :Text, refusal :Text);
  # `sessionToken` is the person's console session: where the alarm service holds Identity it
  # takes the person and the roles from that session itself, and `roles` (what the relaying
  # service verified) only where it does not. `refusal` names why not (`role`, ...).
}

interface SupervisorEvents {
  # Holding this cap grants authority to tell the alarm service which supervisor events are in
  # force (a service restarted, the ledger failed verification). Only the launcher holds it; it
  # grants no action on alarms and nothing on the cell.
  set @0 (events :List(Text)) -> ();
  # The whole set in force now (e.g. `supervisor.service_restarted`); an event not named is over.
}

interface AlarmActionsMinter {
  # Holding this cap grants authority to mint an AlarmActions bound to any service name. Only the
  # launcher holds it (one per holder): an action's relaying service comes from the binding.
  forHolder @0 (holder :Text) -> (cap :AlarmActions);
}

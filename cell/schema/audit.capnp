@0xeb37bd6c36b97d4c;
# The tamper-evident audit ledger.

struct AuditEntry {
  # What a service records. The writer it holds fills in the source service; the caller cannot.
  action @0 :Text;
  person @1 :Text;
  parametersJson @2 :Text;
  # A JSON object.
  result @3 :Text;
  cellMode @4 :Text;
  safetyRevision @5 :UInt64;
  approvalId @6 :Text;
}

struct AuditRecord {
  # An entry as stored, with its place in the keyed hash chain.
  seq @0 :UInt64;
  timeNs @1 :Int64;
  source @2 :Text;
  entry @3 :AuditEntry;
  mac @4 :Text;
}

struct AuditQuery {
  fromNs @0 :Int64;
  toNs @1 :Int64;
  # 0 means no bound.
  person @2 :Text;
  actionPrefix @3 :Text;
  source @4 :Text;
  limit @5 :UInt32 = 200;
}

struct VerifyReport {
  ok @0 :Bool;
  entries @1 :UInt64;
  firstBadSeq @2 :UInt64;
  # 0 when ok.
  reason @3 :Text;
}

interface AuditWriter {
  # Holding this cap grants authority to append entries under one service's name, baked in
  # when the cap was minted; it grants no read, edit or delete.
  append @0 (entry :AuditEntry) -> (seq :UInt64);
  # Returns once the entry is durable.
}

interface AuditReader {
  # Holding this cap grants authority to search and verify the ledger; no write.
  search @0 (query :AuditQuery) -> (records :List(AuditRecord));
  verify @1 () -> (report :VerifyReport);
}

interface AuditMinter {
  # Holding this cap grants authority to mint an AuditWriter for any service name. Only the
  # launcher holds it.
  writerFor @0 (service :Text) -> (writer :AuditWriter);
}

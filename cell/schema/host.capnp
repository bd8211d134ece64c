@0xa3f8d74943450bf0;
# Internal: the launcher's side of a service connection. Not a public interface.

using Safety = import "/safety.capnp";
using Cell = import "/cell.capnp";
using Jobs = import "/jobs.capnp";
using Approval = import "/approval.capnp";
using Alarms = import "/alarms.capnp";
using Audit = import "/audit.capnp";
using Identity = import "/identity.capnp";
using Drives = import "/drives.capnp";
using Drills = import "/drills.capnp";

struct Capabilities {
  # A bundle of capabilities. In `grants` only the fields of the service's row in the authority
  # table are set; in `export` only the ones the service serves.
  safetyState @0 :Safety.SafetyState;
  cellStatus @1 :Cell.CellStatus;
  cellCommand @2 :Cell.CellCommand;
  stop @3 :Cell.Stop;
  driveStatus @4 :Drives.DriveStatus;
  driveCommand @5 :Drives.DriveCommand;
  approvalDesk @6 :Approval.ApprovalDesk;
  approvalRequests @7 :Approval.ApprovalRequests;
  jobOrders @8 :Jobs.JobOrders;
  jobResults @9 :Jobs.JobResults;
  alarmView @10 :Alarms.AlarmView;
  alarmActions @11 :Alarms.AlarmActions;
  auditWriter @12 :Audit.AuditWriter;
  auditReader @13 :Audit.AuditReader;
  auditMinter @14 :Audit.AuditMinter;
  identity @15 :Identity.Identity;
  supervisorEvents @16 :Alarms.SupervisorEvents;
  userAdmin @17 :Identity.UserAdmin;
  # The per-holder minters (see `cell._authority.MINTED`): exported by their issuer, held only
  # by the launcher, which mints each holder its own bound capability.
  jobOrdersMinter @18 :Jobs.JobOrdersMinter;
  approvalRequestsMinter @19 :Approval.ApprovalRequestsMinter;
  approvalDeskMinter @20 :Approval.ApprovalDeskMinter;
  alarmActionsMinter @21 :Alarms.AlarmActionsMinter;
  stopMinter @22 :Cell.StopMinter;
  certificateSessions @23 :Identity.CertificateSessions;
  drillBench @24 :Drills.DrillBench;
  # Served by the launcher itself, in `--sim` only (see `cell._authority.LAUNCHER_SERVES`).
}

interface ServiceHost {
  # Holding this cap is what a service process gets from the launcher at start: its grants, and
  # a place to hand over what it serves. It grants nothing beyond the service's row.
  grants @0 () -> (caps :Capabilities);
  # The capabilities of this service's row, each wrapped in a revocable membrane.
  regrant @1 (name :Text) -> (caps :Capabilities);
  # A fresh wrapper for one granted capability after the old one was revoked; waits until the
  # exporting service is back.
  export @2 (caps :Capabilities) -> ();
  ready @3 () -> ();
  # The service is up; the launcher starts the services that depend on it.
  revocations @4 (seen :UInt64) -> (count :UInt64, names :List(Text));
  # Returns once more than `seen` of this service's grants have been revoked, with the names of
  # all revoked so far, so a holder learns of a dead issuer at once instead of at its next call.
}

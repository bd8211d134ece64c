@0x8f606d33470d8055;
# Fault drills against the simulated cell. The launcher hosts the drill bench in `--sim` only and
# grants it to the web console only; outside `--sim` no process serves or holds it.

struct DrillInfo {
  # One drill of the standard library, as `python -m drills list --json` names it.
  name @0 :Text;
  # What the console shows and `start` takes; never a file path.
  description @1 :Text;
  # One or two sentences from the drill file: what it injects and what it expects.
}

enum StartRefusal {
  # Why a `start` did not start a run; `none` when it did.
  none @0;
  busy @1;
  # A run is going on; one at a time (the drills share one simulated cell).
  unknownDrill @2;
  # A name that is not in the library (or no name at all).
  unavailable @3;
  # The runner could not be started or the library could not be read; `detail` says why.
}

struct ProgressPage {
  # The progress lines of one run from a given index on, as the runner printed them.
  lines @0 :List(Text);
  # Each a JSON object (run-start, drill-start, step, drill-end, run-end; see drills/_results.py).
  nextIndex @1 :UInt64;
  # Pass it as `since` to get the lines after these.
  firstIndex @2 :UInt64;
  # The index of `lines[0]`: above `since` when older lines were dropped to bound the memory.
  finished @3 :Bool;
  # The runner has exited and every line it printed is in the pages up to `nextIndex`.
  exitCode @4 :Int32;
  # Its exit status once finished (0 every drill passed, 1 one failed; negative: killed by a
  # signal, for a cancel or a stop of the cell).
  known @5 :Bool;
  # False when `runId` names no run this launcher knows; every other field is then empty.
}

interface DrillBench {
  # Holding this cap grants authority to run drills of the standard library, by name, against
  # this simulated cell, one run at a time, and to read their progress and reports. It grants no
  # fault injection of its own choosing, no program, path or argument to run, no file outside a
  # run's three report files, and nothing at all outside `--sim` (it is never granted there).
  library @0 () -> (drills :List(DrillInfo), problem :Text);
  # The standard library, in the runner's order; `problem` says why it could not be read (the
  # runner failed or is missing), empty when it was.
  start @1 (names :List(Text)) -> (runId :Text, refusal :StartRefusal, detail :Text);
  # Start one run of the named drills, in the given order. Only names from `library` are taken;
  # `runId` is set when `refusal` is `none`, `detail` says why not otherwise.
  progress @2 (runId :Text, since :UInt64) -> (page :ProgressPage);
  # The run's progress lines from index `since` on (at most 500 per call). Polled; the lines
  # of the last runs are kept in memory, bounded in count and length.
  report @3 (runId :Text, file :Text) -> (found :Bool, content :Data, detail :Text);
  # One file of a run's report: `file` is `index.html`, `report.json` or `junit.xml`, nothing
  # else. `found` false (with `detail`) when the run or the file does not exist (yet).
  cancel @4 (runId :Text) -> (cancelled :Bool);
  # Stop the run (SIGINT, so the runner can put the cell back, then SIGKILL after a grace);
  # false when it is not running.
  current @5 () -> (runId :Text, running :Bool, names :List(Text));
  # The latest run (empty `runId` when there was none since the cell started), so a page
  # opened during a run can follow it.
}

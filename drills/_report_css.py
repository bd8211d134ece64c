"""The report page's inline style: ISA-101 calm grey, colour only for the abnormal, printable."""

from __future__ import annotations

REPORT_CSS = """\
:root {
  --ink: #1e1e1e; --muted: #555; --line: #c4c4c4; --page: #e6e6e6; --card: #fafafa;
  --grey-bar: #b5b5b5; --grey-dark: #6b6b6b; --bad: #b3261e; --bad-bg: #f6d5d2;
  --warn: #8a5a00; --warn-bg: #f3e1b5; --window: #d9d9d9;
}
* { box-sizing: border-box; }
html { font-family: system-ui, "Segoe UI", "DejaVu Sans", Arial, sans-serif; font-size: 15px; }
body { margin: 0; padding: 16px 24px 32px; background: var(--page); color: var(--ink);
  line-height: 1.4; }
header.run, section.summary, section.drill, footer { background: var(--card);
  border: 1px solid var(--line); border-radius: 4px; padding: 12px 18px; margin: 0 0 16px; }
h1 { font-size: 1.5rem; margin: 0 0 6px; }
h2 { font-size: 1.25rem; margin: 0 0 8px; }
h3 { font-size: 1.05rem; margin: 16px 0 6px; }
h4 { font-size: 0.9rem; margin: 0 0 4px; color: var(--muted); }
.verdict { font-size: 1.2rem; margin: 0 0 10px; padding: 6px 10px; border-radius: 3px;
  border: 2px solid var(--grey-dark); display: inline-block; }
.verdict.failed { border-color: var(--bad); background: var(--bad-bg); color: var(--bad); }
.notice { margin: 10px 0 0; padding: 8px 10px; border-left: 4px solid var(--grey-dark);
  background: #efefef; font-size: 0.9rem; }
dl.facts { display: grid; grid-template-columns: repeat(auto-fill, minmax(290px, 1fr));
  gap: 4px 18px; margin: 0; }
dl.facts div { display: flex; gap: 8px; align-items: baseline; }
dl.facts dt { color: var(--muted); font-size: 0.85rem; white-space: nowrap; }
dl.facts dt::after { content: ":"; }
dl.facts dd { margin: 0; overflow-wrap: anywhere; }
dl.drill-facts div:first-child, dl.ledger-facts div:last-child { grid-column: 1 / -1; }
table { border-collapse: collapse; width: 100%; font-size: 0.9rem; }
th, td { border-bottom: 1px solid var(--line); padding: 4px 8px; text-align: left;
  vertical-align: top; }
th { background: #dedede; font-weight: 600; }
td.num, th.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
a { color: #1f4e8c; }
code { font-family: "DejaVu Sans Mono", Consolas, monospace; font-size: 0.85em; }
.outcome { display: inline-block; padding: 0 6px; border-radius: 3px; font-size: 0.85rem;
  border: 1px solid var(--line); background: #eee; color: var(--ink); font-weight: 600; }
.outcome.failed, .outcome.error { background: var(--bad-bg); color: var(--bad);
  border-color: var(--bad); }
.outcome.skipped { color: var(--muted); font-weight: 400; }
h2 .outcome { vertical-align: middle; margin-left: 6px; }
.drill-no { display: inline-block; min-width: 1.6em; text-align: center; color: var(--muted); }
.drill-message { padding: 6px 10px; border-left: 4px solid var(--bad); background: var(--bad-bg); }
.sentence { margin: 2px 0 0; color: var(--muted); font-size: 0.85rem; }
.step-message { margin: 2px 0 0; font-size: 0.85rem; }
tr.failure td { background: #fbeeed; border-left: 4px solid var(--bad); }
tr.failed td, tr.error td { background: #fbeeed; }
tr.skipped td { color: var(--muted); }
.differences { margin: 4px 0 8px; padding-left: 20px; font-size: 0.9rem; font-weight: 600; }
.compare { display: grid; grid-template-columns: 1fr 1fr; gap: 12px; }
.compare pre { margin: 0; padding: 6px 8px; background: #fff; border: 1px solid var(--line);
  white-space: pre-wrap; overflow-wrap: anywhere; font-size: 0.8rem; max-height: 24em;
  overflow: auto; }
.observed pre { border-color: var(--bad); }
figure.timeline-figure { margin: 12px 0 0; }
figcaption { font-size: 0.8rem; color: var(--muted); margin-top: 4px; }
svg.timeline { display: block; background: #fff; border: 1px solid var(--line);
  font-size: 11px; }
svg.timeline text { fill: var(--ink); }
svg.timeline .lane-name { text-anchor: end; font-weight: 600; font-size: 11px; }
svg.timeline .hidden-count { text-anchor: end; fill: var(--muted); font-size: 9px; }
svg.timeline .axis-name { text-anchor: end; fill: var(--muted); }
svg.timeline .tick-label { text-anchor: middle; fill: var(--muted); }
svg.timeline .axis { stroke: var(--grey-dark); }
svg.timeline .grid { stroke: #ececec; }
svg.timeline .lane-bg { fill: none; stroke: #ececec; }
svg.timeline .lane-line { stroke: #d6d6d6; stroke-dasharray: 2 3; }
svg.timeline .none { fill: #9a9a9a; font-style: italic; }
svg.timeline .segment { fill: var(--grey-bar); stroke: #fff; stroke-width: 0.5; }
svg.timeline .segment.abnormal { fill: var(--bad); }
svg.timeline .segment.attention { fill: #d9a441; }
svg.timeline .mark .dot { fill: var(--grey-dark); }
svg.timeline .mark.abnormal .dot { fill: var(--bad); }
svg.timeline .mark.attention .dot { fill: #c08a1d; }
svg.timeline .mark .tick { stroke: var(--ink); stroke-width: 1.5; }
svg.timeline .mark.abnormal .label { fill: var(--bad); }
svg.timeline .mark.attention .label { fill: var(--warn); }
svg.timeline .action-line { stroke: #7d7d7d; stroke-dasharray: 4 3; }
svg.timeline .action-dot { fill: #fff; stroke: var(--grey-dark); }
svg.timeline .action.error .action-dot { stroke: var(--bad); fill: var(--bad-bg); }
svg.timeline .action-no { text-anchor: middle; font-size: 9px; font-weight: 600; }
svg.timeline .end-line { stroke: var(--ink); stroke-width: 1.5; }
svg.timeline .end-flag { fill: var(--ink); }
svg.timeline .end.failed .end-flag, svg.timeline .end.error .end-flag { fill: var(--bad); }
svg.timeline .window { fill: var(--window); opacity: 0.7; }
svg.timeline .expect.failed .window, svg.timeline .expect.error .window { fill: var(--bad-bg);
  stroke: var(--bad); stroke-dasharray: 3 2; }
svg.timeline .reaction { stroke: var(--ink); stroke-width: 2; }
svg.timeline .cause { fill: #fff; stroke: var(--ink); }
svg.timeline .held { fill: var(--ink); }
svg.timeline .miss { stroke: var(--bad); stroke-width: 2.5; fill: none; }
svg.timeline .expect.failed .label, svg.timeline .expect.error .label { fill: var(--bad);
  font-weight: 600; }
svg.timeline .mark:hover .label { font-weight: 700; }
footer { font-size: 0.8rem; color: var(--muted); }
@media print {
  @page { size: A4 landscape; margin: 12mm; }
  html { font-size: 11pt; }
  body { background: #fff; padding: 0; }
  header.run, section.summary, section.drill, footer { border: none; padding: 0;
    background: #fff; }
  section.drill { break-before: page; }
  figure.timeline-figure, tr, .compare { break-inside: avoid; }
  th { background: #fff; border-bottom: 2px solid #000; }
  .notice { background: #fff; }
  .compare pre { max-height: none; overflow: visible; }
  a { color: inherit; text-decoration: none; }
}
"""

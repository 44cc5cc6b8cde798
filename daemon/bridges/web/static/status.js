// The daemon's status as tables (rate, frame sets lost, incomplete frames, latency, recording; per camera its
// drops), and the banner when the web process, the daemon or its stream goes quiet.

export const STREAM_QUIET_MS = 1500; // no pose nor markers for this long: the stream stopped
export const DAEMON_QUIET_MS = 3000; // no status (sent every second) for this long: the daemon is gone

function sum(stages, prefix, key) {
  return Object.entries(stages)
    .filter(([name]) => name.startsWith(prefix))
    .reduce((total, [, counters]) => total + (counters[key] ?? 0), 0);
}

function rows(table, cells) {
  table.replaceChildren(
    ...cells.map((row, i) => {
      const tr = document.createElement("tr");
      for (const cell of row) {
        const td = document.createElement(i === 0 && row.length > 2 ? "th" : "td");
        td.textContent = cell;
        tr.append(td);
      }
      return tr;
    }),
  );
}

export function showStatus(status, elements) {
  const s = status.stages;
  const lost = (s.processing?.dropped ?? 0) + (s.processing?.errors ?? 0) + (s.trigger?.dropped ?? 0)
    + (s.trigger?.stream_dropped ?? 0);
  const f = (v, digits = 1) => (v === null || v === undefined ? "–" : v.toFixed(digits));
  const rec = status.recording ? "recording" : "not recording";
  elements.line.textContent = `${status.mode}, ${f(status.rate_hz)} Hz, latency p99 ${f(status.latency_ms.p99, 2)} ms, ${rec}`;
  rows(elements.table, [
    ["rate", `${f(status.rate_hz)} Hz`],
    ["frame sets", `${status.frames}`],
    ["frame sets lost", `${lost}`],
    ["camera frames incomplete", `${sum(s, "capture.", "incomplete")}`],
    ["latency p50 / p99", `${f(status.latency_ms.p50, 2)} / ${f(status.latency_ms.p99, 2)} ms`],
    ["recording", status.recording ? `yes (${s.recorder?.bytes ?? 0} bytes)` : "no"],
  ]);
  rows(elements.cameras, [
    ["camera", "connected", "dropped", "lost frames", "out of sync"],
    ...Object.entries(status.cameras).map(([id, c]) => [
      id, c.connected ? "yes" : "NO", `${c.dropped}`, `${c.counter_gaps}`, `${c.out_of_sync}`,
    ]),
  ]);
}

// The banner's text now (null: hidden): the web process unreachable, the daemon gone, or its stream stopped.
export function bannerText(stream, now) {
  if (!stream.open) return "mocapd web is not reachable: reconnecting…";
  const since = (topic) => now - (stream.lastAt[topic] ?? stream.openedAt ?? now);
  if (since("status") > DAEMON_QUIET_MS) return "The daemon is gone: no status for " + (since("status") / 1000).toFixed(0) + " s";
  if (Math.min(since("pose"), since("markers")) > STREAM_QUIET_MS) return "The daemon's stream stopped";
  return null;
}

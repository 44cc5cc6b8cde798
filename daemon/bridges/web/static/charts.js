// Strip charts (uPlot) of the last WINDOW_S seconds of joint angles: one chart per joint kind (hip, knee, ankle),
// one line per side, of one angle (flexion by default).

export const WINDOW_S = 10;

const SIDES = [["r", "right", "#ff6060"], ["l", "left", "#60a0ff"]];
const ANGLES = ["flexion", "adduction", "rotation"];

// make() with the 2-D canvases it creates drawn by the CPU (willReadFrequently): chromium would draw them on the
// GPU, which on a machine without one is SwiftShader, and redrawing the charts then costs several times as much.
function onCpuCanvases(make) {
  const getContext = HTMLCanvasElement.prototype.getContext;
  HTMLCanvasElement.prototype.getContext = function (type, options) {
    return getContext.call(this, type, type === "2d" ? { willReadFrequently: true, ...options } : options);
  };
  try {
    return make();
  } finally {
    HTMLCanvasElement.prototype.getContext = getContext;
  }
}

export class Charts {
  // kinds: the joint kinds to chart ("knee" charts r_knee and l_knee); angle: 0, 1 or 2 (ANGLES).
  constructor(element, kinds, angle) {
    this.element = element;
    this.angle = angle;
    this.charts = new Map();
    this.dirty = false;
    const width = Math.max(element.clientWidth, 300);
    for (const kind of kinds) {
      const box = document.createElement("div");
      element.append(box);
      const data = [[], [], []];
      const plot = onCpuCanvases(() => new uPlot(
        {
          title: `${kind} ${ANGLES[angle]} (°)`,
          width,
          height: 130,
          scales: { x: { time: false } },
          axes: [{ stroke: "#aab", grid: { stroke: "#333" } }, { stroke: "#aab", grid: { stroke: "#333" } }],
          series: [{ label: "s" }, ...SIDES.map(([, side, colour]) => ({ label: side, stroke: colour, width: 2 }))],
          legend: { live: false },
        },
        data,
        box,
      ));
      this.charts.set(kind, { plot, data });
    }
  }

  // Add a pose's joint angles at its trigger time (s since the first pose charted); drop what is older than WINDOW_S.
  add(pose) {
    this.t0 ??= pose.t_trigger_ns / 1e9;
    const t = pose.t_trigger_ns / 1e9 - this.t0;
    for (const [kind, { data }] of this.charts) {
      data[0].push(t);
      SIDES.forEach(([prefix], i) => data[i + 1].push(pose.joint_angles_deg[`${prefix}_${kind}`]?.[this.angle] ?? null));
      let old = 0;
      while (data[0][old] < t - WINDOW_S) old += 1;
      if (old) data.forEach((column) => column.splice(0, old));
    }
    this.dirty = true;
  }

  draw() {
    if (!this.dirty) return;
    this.dirty = false;
    for (const { plot, data } of this.charts.values()) plot.setData(data);
  }

  // The last value charted for joint kind, side ("right" or "left"), as uPlot holds it.
  last(kind, side) {
    const { plot } = this.charts.get(kind);
    const column = plot.data[SIDES.findIndex(([, s]) => s === side) + 1];
    return column[column.length - 1];
  }
}

// Biofeedback: one joint angle against a target band, as a large number and bar that are green inside the band
// and amber outside. "live" shows the angle as it is; "peak" the highest value of the last stride, a stride ending
// when the angle falls from its peak by more than half of its range over the last few seconds.

const ANGLES = ["flexion", "adduction", "rotation"];
const RANGE_S = 3;

export class Feedback {
  constructor(elements) {
    this.el = elements; // {root, value, bar, band, title}
    this.settings = { joint: "r_knee", angle: 0, mode: "live", lo: NaN, hi: NaN };
    this.history = [];
    this.cycleMax = -Infinity;
    this.peak = null;
    this.shown = null;
    this.state = "none";
  }

  configure(settings) {
    this.settings = settings;
    this.history = [];
    this.cycleMax = -Infinity;
    this.peak = null;
    const { joint, angle, mode, lo, hi } = settings;
    const band = Number.isFinite(lo) && Number.isFinite(hi) ? ` — target ${lo}° to ${hi}°` : "";
    this.el.title.textContent = `${joint.replace("_", " ")} ${ANGLES[angle]}${mode === "peak" ? ", peak per stride" : ""}${band}`;
  }

  // The value of the pose's angle, or null.
  add(pose) {
    const value = pose.joint_angles_deg[this.settings.joint]?.[this.settings.angle] ?? null;
    if (value === null) return this.show(null);
    if (this.settings.mode !== "peak") return this.show(value);
    const t = pose.t_trigger_ns / 1e9;
    this.history.push([t, value]);
    while (this.history[0][0] < t - RANGE_S) this.history.shift();
    const low = Math.min(...this.history.map(([, v]) => v));
    this.cycleMax = Math.max(this.cycleMax, value);
    if (this.cycleMax - value > (this.cycleMax - low) / 2 && this.cycleMax - low > 5) {
      this.peak = this.cycleMax; // the stride's peak is past
      this.cycleMax = -Infinity;
    }
    return this.show(this.peak);
  }

  show(value) {
    this.shown = value;
    const { lo, hi } = this.settings;
    const banded = Number.isFinite(lo) && Number.isFinite(hi);
    this.state = value === null || !banded ? "none" : value >= lo && value <= hi ? "inside" : "outside";
    this.el.root.classList.toggle("inside", this.state === "inside");
    this.el.root.classList.toggle("outside", this.state === "outside");
    this.el.value.textContent = value === null ? "–" : `${value.toFixed(1)}°`;
    // The bar's scale: the band in the middle third, or -10° to 120° without one.
    const [from, to] = banded ? [lo - (hi - lo || 10), hi + (hi - lo || 10)] : [-10, 120];
    const fraction = (v) => Math.min(1, Math.max(0, (v - from) / (to - from)));
    this.el.bar.style.width = value === null ? "0" : `${fraction(value) * 100}%`;
    this.el.band.hidden = !banded;
    if (banded) {
      this.el.band.style.left = `${fraction(lo) * 100}%`;
      this.el.band.style.width = `${(fraction(hi) - fraction(lo)) * 100}%`;
    }
  }

  // The bar's colour as the browser draws it (an "rgb(...)" string).
  colour() {
    return getComputedStyle(this.el.bar).backgroundColor;
  }
}

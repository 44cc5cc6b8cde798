// The display's page: the stream (stream.js) to the 3-D view, the charts, the biofeedback, the status and the
// controls; everything is drawn once per animation frame. window.mocapdDisplay exposes the page's state.
import { Charts } from "/static/charts.js";
import { Controls } from "/static/controls.js";
import { Feedback } from "/static/feedback.js";
import { readSettings, writeSettings } from "/static/settings.js";
import { bannerText, showStatus } from "/static/status.js";
import { Stream } from "/static/stream.js";
import { View3D } from "/static/view3d.js";

const $ = (id) => document.getElementById(id);
const settings = readSettings();
const view = new View3D($("scene"));
const charts = new Charts($("charts"), settings.charts.split(",").filter(Boolean), Number(settings.chart_angle));
const feedback = new Feedback({ root: $("feedback"), value: $("fb-value"), bar: $("fb-bar"), band: $("fb-band"),
  title: $("fb-title") });
// pose: the last received; markers: the last drawn (the same while frozen).
const state = { drawn: 0, fps: 0, pose: null, markers: null, status: null, description: null, calibration: null,
  frozen: false };

async function loadCameras() {
  const answer = await (await fetch("/cameras")).json();
  view.setCameras(answer.cameras);
  view.setConnected(state.status?.cameras);
  state.cameras = answer;
}

const stream = new Stream(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`, {
  open() {
    stream.openedAt = performance.now();
    loadCameras();
  },
  description(message) {
    state.description = message;
    view.setDescription(message);
    fillJoints(message);
  },
  pose(message) {
    state.pose = message;
    if (state.frozen) return;
    view.setPose(message);
    charts.add(message);
    feedback.add(message);
  },
  markers(message) {
    if (state.frozen) return;
    state.markers = message;
    view.setMarkers(message);
  },
  status(message) {
    state.status = message;
    showStatus(message, { line: $("status-line"), table: $("status-table"), cameras: $("cameras-table") });
    view.setConnected(message.cameras);
  },
  calibration(message) {
    state.calibration = message;
    controls?.calibration(message);
    if (message.phase === "done") loadCameras();
  },
});

const controls = settings.token
  ? new Controls(stream, settings.token, {
    root: $("controls"), recordName: $("record-name"), recordStart: $("record-start"), recordStop: $("record-stop"),
    subject: $("calibrate-subject"), wand: $("calibrate-wand"), wandSeconds: $("wand-seconds"),
    result: $("control-result"), coverage: $("coverage"),
  })
  : null;

// --- biofeedback settings, kept in the URL ---
function fillJoints(description) {
  const select = $("fb-joint");
  const names = description.joints.map((j) => j.name);
  if ([...select.options].map((o) => o.value).join() === names.join()) return;
  select.replaceChildren(...names.map((name) => new Option(name.replace("_", " "), name)));
  select.value = names.includes(settings.joint) ? settings.joint : names[0];
}

function applyFeedback() {
  Object.assign(settings, {
    joint: $("fb-joint").value || settings.joint, angle: $("fb-angle").value, mode: $("fb-mode").value,
    lo: $("fb-low").value, hi: $("fb-high").value,
  });
  writeSettings(settings);
  feedback.configure({ joint: settings.joint, angle: Number(settings.angle), mode: settings.mode,
    lo: settings.lo === "" ? NaN : Number(settings.lo), hi: settings.hi === "" ? NaN : Number(settings.hi) });
}

$("fb-joint").replaceChildren(new Option(settings.joint.replace("_", " "), settings.joint));
$("fb-angle").value = settings.angle;
$("fb-mode").value = settings.mode;
$("fb-low").value = settings.lo;
$("fb-high").value = settings.hi;
$("feedback-form").addEventListener("change", applyFeedback);
applyFeedback();

function setFull(on) {
  document.body.classList.toggle("feedback-only", on);
  settings.full = on ? "1" : "";
  writeSettings(settings);
}
$("full-button").onclick = () => {
  setFull(true);
  document.documentElement.requestFullscreen?.().catch(() => {});
};
document.addEventListener("keydown", (event) => event.key === "Escape" && setFull(false));
setFull(settings.full === "1");
$("follow").onchange = (event) => (view.follow = event.target.checked);
$("freeze").onchange = (event) => (state.frozen = event.target.checked); // the 3-D view, charts and bar stop

// --- one draw per animation frame ---
let second = { start: performance.now(), drawn: 0 };
function frame(now) {
  if (!document.body.classList.contains("feedback-only")) {
    view.draw();
    charts.draw();
  }
  state.drawn += 1;
  if (now - second.start >= 1000) {
    state.fps = ((state.drawn - second.drawn) * 1000) / (now - second.start);
    second = { start: now, drawn: state.drawn };
    $("drawn").textContent = `${state.fps.toFixed(0)} frames/s drawn`;
  }
  const banner = bannerText(stream, now);
  $("banner").hidden = banner === null;
  if (banner !== null) $("banner").textContent = banner;
  requestAnimationFrame(frame);
}
requestAnimationFrame(frame);

window.mocapdDisplay = { state, stream, view, charts, feedback, controls, settings, bannerText: () => bannerText(stream, performance.now()) };

// The 3-D view: the floor grid in the GCS (mm, Z up), the cameras of the calibration, the markers, each segment's
// axes and a stick figure from each segment's origin to its children's; orbit, pan and zoom, following the subject.
import * as THREE from "three";
import { OrbitControls } from "/static/vendor/OrbitControls.js";

export const LABELLED_COLOUR = 0xffd000;
export const UNLABELLED_COLOUR = 0xff30ff;
const MAX_MARKERS = 256;
const MAX_SEGMENTS = 64;
const MARKER_RADIUS_MM = 14;
const AXIS_MM = 120;
const CAMERA_COLOUR = 0x70a0ff;
const DISCONNECTED_COLOUR = 0xff2020;

function markerMesh(colour) {
  const mesh = new THREE.InstancedMesh(
    new THREE.SphereGeometry(MARKER_RADIUS_MM, 12, 8),
    new THREE.MeshBasicMaterial({ color: colour }),
    MAX_MARKERS,
  );
  mesh.count = 0;
  mesh.frustumCulled = false;
  return mesh;
}

// x red, y green, z blue, each of one colour (three's own fade to orange and lime, near the markers' yellow).
function axesHelper(length) {
  return new THREE.AxesHelper(length).setColors(0xff2020, 0x20ff20, 0x4060ff);
}

function textSprite(text) {
  const canvas = document.createElement("canvas");
  canvas.width = 128;
  canvas.height = 48;
  const ctx = canvas.getContext("2d");
  ctx.fillStyle = "#ffffff";
  ctx.font = "32px sans-serif";
  ctx.fillText(text, 4, 36);
  const sprite = new THREE.Sprite(new THREE.SpriteMaterial({ map: new THREE.CanvasTexture(canvas) }));
  sprite.scale.set(240, 90, 1);
  return sprite;
}

export class View3D {
  constructor(canvas) {
    this.canvas = canvas;
    this.renderer = new THREE.WebGLRenderer({ canvas, antialias: false });
    this.renderer.setPixelRatio(1);
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x101418);
    this.camera = new THREE.PerspectiveCamera(50, 1, 10, 100000);
    this.camera.up.set(0, 0, 1);
    this.camera.position.set(2600, -2800, 1700);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.target.set(0, 0, 900);
    this.controls.update();
    this.follow = true;

    const grid = new THREE.GridHelper(8000, 16, 0x556070, 0x303840);
    grid.rotation.x = Math.PI / 2; // the helper lies in XZ; the GCS floor is XY
    this.scene.add(grid);
    this.scene.add(axesHelper(500));

    this.labelled = markerMesh(LABELLED_COLOUR);
    this.unlabelled = markerMesh(UNLABELLED_COLOUR);
    this.scene.add(this.labelled, this.unlabelled);

    const sticks = new THREE.BufferGeometry(); // one line per segment with a parent: MAX_SEGMENTS × 2 ends × xyz
    sticks.setAttribute("position", new THREE.BufferAttribute(new Float32Array(MAX_SEGMENTS * 6), 3));
    this.sticks = new THREE.LineSegments(sticks, new THREE.LineBasicMaterial({ color: 0xffffff }));
    this.sticks.frustumCulled = false;
    this.scene.add(this.sticks);
    this.axes = new Map();
    this.cameras = new Map();
    this.parents = new Map();
    this.matrix = new THREE.Matrix4();
    this.resize();
  }

  resize() {
    const { clientWidth: w, clientHeight: h } = this.canvas;
    if (w && h && (this.canvas.width !== w || this.canvas.height !== h)) {
      this.renderer.setSize(w, h, false);
      this.camera.aspect = w / h;
      this.camera.updateProjectionMatrix();
    }
  }

  setDescription(description) {
    this.parents = new Map(description.segments.map((s) => [s.name, s.parent]));
  }

  // cameras: the server's /cameras list; connected: the status's cameras (id → {connected}), or null.
  setCameras(cameras) {
    for (const object of this.cameras.values()) this.scene.remove(object);
    this.cameras.clear();
    for (const c of cameras) {
      const group = new THREE.Group();
      const body = new THREE.Mesh(
        new THREE.ConeGeometry(120, 260, 4, 1, true),
        new THREE.MeshBasicMaterial({ color: CAMERA_COLOUR, wireframe: true }),
      );
      body.rotation.x = -Math.PI / 2; // the cone's apex along -z: at the camera, opening along its view (+z)
      body.position.z = 130;
      group.add(body);
      const label = textSprite(c.id);
      label.position.set(0, 0, -200);
      group.add(label);
      group.position.fromArray(c.position_mm);
      group.up.fromArray(c.up);
      group.lookAt(new THREE.Vector3().fromArray(c.position_mm).add(new THREE.Vector3().fromArray(c.direction)));
      group.userData.body = body;
      this.scene.add(group);
      this.cameras.set(c.id, group);
    }
  }

  setConnected(statusCameras) {
    for (const [id, group] of this.cameras) {
      const connected = statusCameras?.[id]?.connected ?? true;
      group.userData.body.material.color.setHex(connected ? CAMERA_COLOUR : DISCONNECTED_COLOUR);
    }
  }

  setMarkers(markers) {
    let n = 0;
    for (const m of markers.labelled) {
      if (m.xyz_mm && n < MAX_MARKERS) this.labelled.setMatrixAt(n++, this.matrix.makeTranslation(...m.xyz_mm));
    }
    this.labelled.count = n;
    this.labelled.instanceMatrix.needsUpdate = true;
    n = 0;
    for (const m of markers.unlabelled) {
      if (n < MAX_MARKERS) this.unlabelled.setMatrixAt(n++, this.matrix.makeTranslation(...m.xyz_mm));
    }
    this.unlabelled.count = n;
    this.unlabelled.instanceMatrix.needsUpdate = true;
  }

  setPose(pose) {
    const origins = new Map();
    for (const s of pose.segments) {
      let axes = this.axes.get(s.name);
      if (!axes) {
        axes = axesHelper(AXIS_MM);
        axes.matrixAutoUpdate = false;
        this.scene.add(axes);
        this.axes.set(s.name, axes);
      }
      axes.visible = s.tracked;
      if (!s.tracked) continue;
      const [o, R] = [s.origin_mm, s.R];
      // R is GCS → LCS (its rows are the segment's axes in the GCS): the segment's frame in the world is Rᵀ, o.
      axes.matrix.set(R[0][0], R[1][0], R[2][0], o[0], R[0][1], R[1][1], R[2][1], o[1],
        R[0][2], R[1][2], R[2][2], o[2], 0, 0, 0, 1);
      origins.set(s.name, o);
    }
    const position = this.sticks.geometry.getAttribute("position");
    let n = 0;
    for (const [name, origin] of origins) {
      const parent = origins.get(this.parents.get(name));
      if (parent && n < MAX_SEGMENTS) position.array.set([...parent, ...origin], 6 * n++);
    }
    position.needsUpdate = true;
    this.sticks.geometry.setDrawRange(0, 2 * n);
    const root = [...this.parents].find(([, parent]) => parent === null)?.[0];
    const centre = origins.get(root);
    if (this.follow && centre) {
      const shift = new THREE.Vector3(centre[0], centre[1], this.controls.target.z).sub(this.controls.target);
      this.controls.target.add(shift);
      this.camera.position.add(shift);
    }
  }

  draw() {
    this.resize();
    this.controls.update();
    this.renderer.render(this.scene, this.camera);
  }

  // Where the GCS point xyz (mm) is drawn: [x, y] CSS pixels from the canvas's top left.
  project(xyz) {
    const v = new THREE.Vector3(...xyz).project(this.camera);
    return [((v.x + 1) / 2) * this.canvas.clientWidth, ((1 - v.y) / 2) * this.canvas.clientHeight];
  }
}

// Grasping (Fig. 5.5 of the dissertation): a polygon drawn or loaded from parts/brackets,
// Grasping.analyzeShapeUncertainty as an asynchronous call with progress and cancel, the
// grasps by Q with their jaws, the whisker diagram, and analyzePoseUncertainty's simulation.
import { clearError, connect, keyField, request, showError } from "/web/brass.js";

const $ = (id) => document.getElementById(id);
const canvas = $("part");
const ctx = canvas.getContext("2d");
const errorBox = $("error");

// What the page holds, for tests (window.brassGrasping).
const state = { polygon: [], grasps: [], selected: -1, filtered: null, progress: 0,
                analysing: false, status: "", successRate: null, ready: false };
window.brassGrasping = state;
let service = null;
let running = null;
let scale = 60;
let origin = [80, 440];
let dragging = -1;
let partsVersion = 1;

const toPx = ([x, y]) => [origin[0] + x * scale, origin[1] - y * scale];
const toPart = (u, v) => [(u - origin[0]) / scale, (origin[1] - v) / scale];
function eventPart(event) {
  const box = canvas.getBoundingClientRect();
  return toPart((event.clientX - box.left) * (canvas.width / box.width),
                (event.clientY - box.top) * (canvas.height / box.height));
}

function centroid(points) {
  let area = 0, cx = 0, cy = 0;
  points.forEach(([x0, y0], i) => {
    const [x1, y1] = points[(i + 1) % points.length];
    const cross = x0 * y1 - x1 * y0;
    area += cross; cx += (x0 + x1) * cross; cy += (y0 + y1) * cross;
  });
  return Math.abs(area) < 1e-12 ? points[0] : [cx / (3 * area), cy / (3 * area)];
}

function fit() {  // part units -> pixels, keeping the part in view
  if (state.polygon.length < 2) { scale = 60; origin = [80, 440]; return; }
  const xs = state.polygon.map((p) => p[0]), ys = state.polygon.map((p) => p[1]);
  const [w, h] = [Math.max(...xs) - Math.min(...xs), Math.max(...ys) - Math.min(...ys)];
  scale = Math.min((canvas.width - 160) / Math.max(w, 1e-3), (canvas.height - 160) / Math.max(h, 1e-3));
  origin = [80 - Math.min(...xs) * scale, canvas.height - 80 + Math.min(...ys) * scale];
}

// A grasp's approach direction: its filtered edge's inward normal turned by its angle.
function direction(grasp) {
  const poly = state.filtered || state.polygon;
  const [a, b] = [poly[grasp.edge], poly[(grasp.edge + 1) % poly.length]];
  const length = Math.hypot(b[0] - a[0], b[1] - a[1]);
  const n = [-(b[1] - a[1]) / length, (b[0] - a[0]) / length];
  const phi = (grasp.angle * Math.PI) / 180;
  return [n[0] * Math.cos(phi) - n[1] * Math.sin(phi), n[0] * Math.sin(phi) + n[1] * Math.cos(phi)];
}

function diameter() {
  let far = 0;
  for (const p of state.polygon) for (const q of state.polygon) far = Math.max(far, Math.hypot(p[0] - q[0], p[1] - q[1]));
  return far;
}

function jawWidth() {  // part units (the service's default: 25% of the diameter)
  const given = Number($("width").value);
  return given > 0 ? given : 0.25 * diameter();
}

function draw() {
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const poly = state.polygon;
  if (poly.length) {
    ctx.fillStyle = "rgba(52, 73, 94, .15)"; ctx.strokeStyle = "#34495e"; ctx.lineWidth = 2;
    ctx.beginPath();
    poly.forEach((p, i) => (i ? ctx.lineTo(...toPx(p)) : ctx.moveTo(...toPx(p))));
    if (poly.length > 2) ctx.closePath();
    ctx.fill(); ctx.stroke();
    ctx.fillStyle = "#34495e";
    for (const p of poly) { ctx.beginPath(); ctx.arc(...toPx(p), 5, 0, 7); ctx.fill(); }
    if (poly.length > 2) {
      const c = toPx(centroid(poly));
      ctx.strokeStyle = "#c0392b"; ctx.beginPath();
      ctx.moveTo(c[0] - 6, c[1]); ctx.lineTo(c[0] + 6, c[1]); ctx.moveTo(c[0], c[1] - 6); ctx.lineTo(c[0], c[1] + 6); ctx.stroke();
    }
  }
  const grasp = state.grasps[state.selected];
  if (grasp) {  // the two jaws, squeezing along the approach direction
    const d = direction(grasp), u = [-d[1], d[0]], w = jawWidth();
    const side = grasp.angle >= 0 ? 1 : -1;  // the jaw lies left of the approach line for phi >= 0
    // The second jaw meets the part's farthest point within the jaws' lateral span.
    let reach = 0;
    poly.forEach((a, i) => {
      const b = poly[(i + 1) % poly.length];
      for (let t = 0; t <= 1; t += 0.02) {
        const q = [a[0] + t * (b[0] - a[0]) - grasp.point[0], a[1] + t * (b[1] - a[1]) - grasp.point[1]];
        const lateral = side * (q[0] * u[0] + q[1] * u[1]);
        if (lateral >= -1e-9 && lateral <= w) reach = Math.max(reach, q[0] * d[0] + q[1] * d[1]);
      }
    });
    const jaw = (at) => {
      const a = [at[0], at[1]], b = [at[0] + side * u[0] * w, at[1] + side * u[1] * w];
      ctx.beginPath(); ctx.moveTo(...toPx(a)); ctx.lineTo(...toPx(b)); ctx.stroke();
    };
    ctx.strokeStyle = "#2e86de"; ctx.lineWidth = 6;
    jaw(grasp.point);
    jaw([grasp.point[0] + d[0] * reach, grasp.point[1] + d[1] * reach]);
    ctx.lineWidth = 1; ctx.setLineDash([4, 4]);
    ctx.beginPath(); ctx.moveTo(...toPx([grasp.point[0] - d[0], grasp.point[1] - d[1]]));
    ctx.lineTo(...toPx([grasp.point[0] + d[0] * (reach + 1), grasp.point[1] + d[1] * (reach + 1)])); ctx.stroke();
    ctx.setLineDash([]);
  }
  canvas.dataset.vertices = String(poly.length);
}

// --- editing -----------------------------------------------------------------------------
canvas.addEventListener("pointerdown", (event) => {
  const [x, y] = eventPart(event);
  dragging = state.polygon.findIndex(([px, py]) => Math.hypot(px - x, py - y) * scale < 9);
  if (dragging < 0) { state.polygon.push([x, y]); forget(); draw(); }
});
canvas.addEventListener("pointermove", (event) => {
  if (dragging < 0) return;
  state.polygon[dragging] = eventPart(event); forget(); draw();
});
window.addEventListener("pointerup", () => { dragging = -1; });
$("clear").addEventListener("click", () => { state.polygon = []; forget(); fit(); draw(); });

function forget() {  // the grasps belong to the polygon they were found on
  state.grasps = []; state.selected = -1; state.filtered = null;
  $("grasps").replaceChildren(); $("whiskers").hidden = true; $("simulate").disabled = true;
}

$("parts").addEventListener("change", async (event) => {
  if (!event.target.value) return;
  try {
    const response = await fetch(`/datasets/parts/brackets/files/${event.target.value}?version=${partsVersion}`);
    if (!response.ok) throw new Error(`cannot read ${event.target.value}: HTTP ${response.status}`);
    const part = await response.json();
    state.polygon = part.polygon.map(([x, y]) => [x, y]);
    forget(); fit(); draw();
  } catch (error) { showError(errorBox, error); }
});

// --- analysing -----------------------------------------------------------------------------
function shapeInputs() {
  const relative = $("relative").checked;
  const inputs = {
    polygon: state.polygon,
    vertex_std: Number($("vertex-std").value),
    com_std: Number($("com-std").value),
    relative,
    friction: Number($("friction").value),
    perturbations: [Number($("perturbations").value)],
    push_model: $("push-model").value,
  };
  // relative: the service reads the jaw width in units of the part's diameter
  if (Number($("width").value) > 0) inputs.gripper_width = jawWidth() / (relative ? diameter() : 1);
  return inputs;
}

$("analyse").addEventListener("click", async () => {
  clearError(errorBox); forget();
  state.analysing = true; state.progress = 0; state.status = "queued";
  $("analyse").disabled = true; $("cancel").disabled = false;
  $("progress").value = 0; $("analysis").textContent = "queued…";
  const inputs = shapeInputs();
  try {
    running = await service.analyzeShapeUncertainty.submit(inputs);
    const outputs = await running.result((progress, status) => {
      state.progress = progress; state.status = status;
      $("progress").value = progress; $("analysis").textContent = `${status}…`;
    });
    state.progress = 1; state.status = "done"; $("progress").value = 1;
    const g = outputs.grasps;
    state.filtered = outputs.filtered;
    state.grasps = g.quality.map((quality, i) => ({ quality, point: g.points[i], edge: g.edges[i], angle: g.angles[i] }))
      .sort((a, b) => b.quality - a.quality);
    $("analysis").textContent = `${state.grasps.length} grasps, best Q ${outputs.best.quality.toFixed(3)}; ` +
      `${outputs.evaluations} evaluations`;
    listGrasps();
    select(0);
    service.whiskerDiagram(inputs).then(({ svg }) => {  // an <img>: the SVG runs no script
      const image = $("whiskers");
      image.src = URL.createObjectURL(new Blob([svg], { type: "image/svg+xml" }));
      image.hidden = false;
    }).catch((error) => showError(errorBox, error));
  } catch (error) {
    state.status = error.type === "CallCancelled" ? "cancelled" : "failed";
    $("analysis").textContent = state.status;
    showError(errorBox, error);
  } finally {
    state.analysing = false; running = null;
    $("analyse").disabled = false; $("cancel").disabled = true;
  }
});

$("cancel").addEventListener("click", async () => {
  if (!running) return;
  try { await running.cancel(); $("analysis").textContent = "cancelling…"; }
  catch (error) { showError(errorBox, error); }
});

function listGrasps() {
  const table = $("grasps");
  table.replaceChildren();
  const head = table.insertRow();
  for (const title of ["#", "Q", "edge", "angle °"]) head.append(Object.assign(document.createElement("th"), { textContent: title }));
  state.grasps.forEach((grasp, i) => {
    const row = table.insertRow();
    for (const text of [i + 1, grasp.quality.toFixed(3), grasp.edge, grasp.angle.toFixed(1)]) row.insertCell().textContent = String(text);
    row.addEventListener("click", () => select(i));
  });
}

function select(i) {
  state.selected = i; state.successRate = null;
  [...$("grasps").rows].slice(1).forEach((row, j) => row.classList.toggle("selected", j === i));
  $("simulate").disabled = i < 0; $("simulation").textContent = "";
  draw();
}

$("simulate").addEventListener("click", async () => {
  const grasp = state.grasps[state.selected];
  if (!grasp) return;
  const d = direction(grasp), u = [-d[1], d[0]], w = jawWidth(), com = centroid(state.polygon);
  const offset = (grasp.point[0] - com[0]) * u[0] + (grasp.point[1] - com[1]) * u[1] + (grasp.angle >= 0 ? w / 2 : -w / 2);
  $("simulation").textContent = "simulating…";
  try {
    const answer = await service.analyzePoseUncertainty({
      polygon: state.polygon, approach_direction: d, center_of_mass: com, offset, gripper_width: w,
      position_std: Number($("pos-std").value), orientation_std: Number($("rot-std").value), samples: 100,
    });
    state.successRate = answer.success_rate;
    $("simulation").textContent = `success rate ${(100 * answer.success_rate).toFixed(0)}% of 100 sampled poses (Q ${answer.quality.toFixed(3)})`;
  } catch (error) {
    $("simulation").textContent = ""; showError(errorBox, error);
  }
});

// --- start -----------------------------------------------------------------------------
keyField($("key"));
(async () => {
  try {
    service = await connect("example/Grasping");
    partsVersion = (await request("GET", "/datasets/parts/brackets")).latest;
    const { files } = await request("GET", `/datasets/parts/brackets/files?version=${partsVersion}`);
    for (const { path } of files) {
      const name = path.replace(/^\//, "");
      if (name.endsWith(".json")) $("parts").append(new Option(name.replace(/\.json$/, ""), name));
    }
  } catch (error) {
    showError(errorBox, error);
  }
  draw();
  state.ready = true;
  document.body.dataset.ready = "1";
})();

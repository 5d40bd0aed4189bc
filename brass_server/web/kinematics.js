// Kinematics and planning (Fig. 5.4 of the dissertation): Kinematics.forwardKinematics per
// joint frame to draw the arm, inverseKinematics on a click, Trajopt.plan around boxes.
import { clearError, connect, keyField, request, showError } from "/web/brass.js";

const $ = (id) => document.getElementById(id);
const canvas = $("scene");
const ctx = canvas.getContext("2d");
const errorBox = $("error");

// Everything the page knows, exposed for tests and the curious (window.brassKinematics).
const state = {
  robot: "", manipulator: "", joints: [], limits: [], planar: true, frames: [],
  points: [], tip: null, goal: null, goalPoints: [], obstacles: [], path: [],
  plan: null, view: 1.2, fkMs: [], ready: false, drawn: 0,
};
window.brassKinematics = state;
let kin = null;
let planner = null;
let pending = 0;
let latest = 0;

// --- geometry: metres <-> pixels -------------------------------------------------------
const px = (x, y) => [canvas.width / 2 + (x / state.view) * (canvas.height / 2),
                      canvas.height / 2 - (y / state.view) * (canvas.height / 2)];
const metres = (u, v) => [((u - canvas.width / 2) / (canvas.height / 2)) * state.view,
                          -((v - canvas.height / 2) / (canvas.height / 2)) * state.view];
function eventMetres(event) {
  const box = canvas.getBoundingClientRect();
  return metres((event.clientX - box.left) * (canvas.width / box.width),
                (event.clientY - box.top) * (canvas.height / box.height));
}
const heading = (pose) => Math.atan2(pose[1][0], pose[0][0]);

// --- drawing ---------------------------------------------------------------------------
function drawArm(points, style, width) {
  ctx.strokeStyle = style; ctx.lineWidth = width; ctx.lineCap = "round";
  ctx.beginPath();
  points.forEach(([x, y], i) => (i ? ctx.lineTo(...px(x, y)) : ctx.moveTo(...px(x, y))));
  ctx.stroke();
  ctx.fillStyle = style;
  for (const [x, y] of points) { ctx.beginPath(); ctx.arc(...px(x, y), width / 1.5, 0, 7); ctx.fill(); }
}

function draw() {
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  ctx.strokeStyle = "#e4e7ec"; ctx.lineWidth = 1;
  for (let g = -Math.ceil(state.view * 4); g <= state.view * 4; g++) {
    const [u] = px(g / 4, 0); const [, v] = px(0, g / 4);
    ctx.beginPath(); ctx.moveTo(u, 0); ctx.lineTo(u, canvas.height); ctx.stroke();
    ctx.beginPath(); ctx.moveTo(0, v); ctx.lineTo(canvas.width, v); ctx.stroke();
  }
  ctx.fillStyle = "rgba(200, 60, 40, .35)"; ctx.strokeStyle = "#a33";
  for (const o of state.obstacles) {
    const [u0, v0] = px(o.x - o.w / 2, o.y + o.h / 2); const [u1, v1] = px(o.x + o.w / 2, o.y - o.h / 2);
    ctx.fillRect(u0, v0, u1 - u0, v1 - v0); ctx.strokeRect(u0, v0, u1 - u0, v1 - v0);
  }
  if (state.path.length) {
    ctx.strokeStyle = "#2a7"; ctx.lineWidth = 2; ctx.setLineDash([5, 4]);
    ctx.beginPath();
    state.path.forEach(([x, y], i) => (i ? ctx.lineTo(...px(x, y)) : ctx.moveTo(...px(x, y))));
    ctx.stroke(); ctx.setLineDash([]);
  }
  if (state.goalPoints.length) drawArm(state.goalPoints, "rgba(40, 90, 200, .3)", 8);
  if (state.points.length) drawArm(state.points, "#34495e", state.planar ? 10 : 6);
  if (state.tip) {  // the tip's pose as an arrow
    const [u, v] = px(state.tip.x, state.tip.y);
    const length = 40, a = -state.tip.heading;
    const [eu, ev] = [u + length * Math.cos(a), v + length * Math.sin(a)];
    ctx.strokeStyle = "#e67e22"; ctx.fillStyle = "#e67e22"; ctx.lineWidth = 3;
    ctx.beginPath(); ctx.moveTo(u, v); ctx.lineTo(eu, ev); ctx.stroke();
    ctx.beginPath(); ctx.moveTo(eu, ev);
    ctx.lineTo(eu - 12 * Math.cos(a - 0.4), ev - 12 * Math.sin(a - 0.4));
    ctx.lineTo(eu - 12 * Math.cos(a + 0.4), ev - 12 * Math.sin(a + 0.4)); ctx.fill();
  }
  state.drawn += 1;
  canvas.dataset.drawn = String(state.drawn);
}

// --- kinematics ------------------------------------------------------------------------
async function armPoints(joints) {
  const frames = [...state.frames, null];  // each joint's frame, then the tip
  const poses = await Promise.all(frames.map((frame) =>
    kin.forwardKinematics({ manipulator: state.manipulator, joints, frame })));
  return { points: poses.map(({ pose }) => [pose[0][3], pose[1][3]]), tip: poses.at(-1).pose };
}

async function update() {
  const ticket = ++latest;
  const began = performance.now();
  pending += 1;
  try {
    const { points, tip } = await armPoints(state.joints);
    if (ticket !== latest) return;  // a newer slider position is on its way
    state.points = points;
    state.tip = { x: tip[0][3], y: tip[1][3], heading: heading(tip) };
    state.fkMs.push(performance.now() - began);
    $("fk").textContent = `tip ${state.tip.x.toFixed(3)}, ${state.tip.y.toFixed(3)} m, ` +
      `heading ${(state.tip.heading * 180 / Math.PI).toFixed(1)}°`;
    clearError(errorBox);
    draw();
  } catch (error) {
    showError(errorBox, error);
  } finally {
    pending -= 1;
  }
}

function sliders() {
  const box = $("joints");
  box.replaceChildren();
  state.limits.forEach(([lower, upper, name], i) => {
    const label = document.createElement("label");
    const input = document.createElement("input");
    Object.assign(input, { type: "range", min: lower, max: upper, step: 0.001, value: state.joints[i] });
    input.dataset.joint = String(i);
    input.addEventListener("input", () => { state.joints[i] = Number(input.value); update(); });
    label.append(`${name} `, input);
    box.append(label);
  });
}

function setJoints(joints) {
  state.joints = [...joints];
  document.querySelectorAll("#joints input").forEach((input, i) => { input.value = state.joints[i]; });
  return update();
}

async function chooseRobot(robot) {
  state.ready = false;
  state.robot = robot;
  [kin, planner] = await Promise.all([
    connect("example/Kinematics", { robot }), connect("example/Trajopt", { robot })]);
  const { robot: described } = await kin.describeRobot({});
  const manipulator = described.manipulators[0];
  state.manipulator = manipulator.name;
  const byName = Object.fromEntries(described.joints.map((j) => [j.name, j]));
  const chain = manipulator.joints.map((name) => byName[name]);
  state.planar = chain.every((j) => ["RZ", "PX", "PY"].includes(j.type));
  state.frames = manipulator.joints;
  state.limits = chain.map((j) => [Math.max(j.lower, -Math.PI), Math.min(j.upper, Math.PI), j.name]);
  state.joints = state.limits.map(([lower, upper]) => (lower <= 0 && 0 <= upper ? 0 : (lower + upper) / 2));
  const atZero = await armPoints(state.joints.map(() => 0));
  const reach = atZero.points.reduce((far, [x, y]) => Math.max(far, Math.hypot(x, y)), 0);
  const travel = chain.filter((j) => j.type.startsWith("P")).reduce((far, j) => Math.max(far, Math.abs(j.lower), Math.abs(j.upper)), 0);
  state.view = Math.max(reach, travel) * 1.15 + 0.1;
  state.obstacles = []; state.path = []; state.goal = null; state.goalPoints = [];
  sliders();
  if (state.joints.every((q) => q === 0)) {  // already computed: draw it at once
    state.points = atZero.points;
    state.tip = { x: atZero.tip[0][3], y: atZero.tip[1][3], heading: heading(atZero.tip) };
    draw();
  } else {
    await update();
  }
  state.ready = true;
  document.body.dataset.ready = "1";
}

// --- clicks: IK targets, box obstacles ---------------------------------------------------
let dragStart = null;
canvas.addEventListener("pointerdown", (event) => {
  if (event.shiftKey) dragStart = eventMetres(event);
});
canvas.addEventListener("pointerup", async (event) => {
  const [x, y] = eventMetres(event);
  if (dragStart) {
    const [x0, y0] = dragStart; dragStart = null;
    const [w, h] = [Math.abs(x - x0), Math.abs(y - y0)];
    if (w > 0.01 && h > 0.01) state.obstacles.push({ x: (x + x0) / 2, y: (y + y0) / 2, w, h });
    draw();
    return;
  }
  await target(x, y, document.querySelector("input[name=mode]:checked").value);
});

async function target(x, y, mode) {
  const inputs = { manipulator: state.manipulator, seed: state.joints, mode, timeout_s: 0.05 };
  if (mode === "pose") {
    const a = Math.atan2(y, x);  // the tip points away from the base
    inputs.pose = [[Math.cos(a), -Math.sin(a), 0, x], [Math.sin(a), Math.cos(a), 0, y], [0, 0, 1, 0], [0, 0, 0, 1]];
  } else {
    inputs.position = [x, y, 0];
  }
  try {
    const answer = await kin.inverseKinematics(inputs);
    if (!answer.success) {
      $("ik").textContent = `unreachable: (${x.toFixed(2)}, ${y.toFixed(2)}) is ${answer.error[0].toFixed(3)} m away at best`;
      $("ik").dataset.result = "unreachable";
      return;
    }
    $("ik").dataset.result = "reached";
    if ($("as-goal").checked) {  // the plan's goal, shown as a ghost; the arm stays
      $("ik").textContent = `goal set at (${x.toFixed(2)}, ${y.toFixed(2)}): press Plan`;
      state.goal = answer.joints;
      state.goalPoints = (await armPoints(answer.joints)).points;
      draw();
    } else {
      $("ik").textContent = `reached (${x.toFixed(2)}, ${y.toFixed(2)})`;
      await setJoints(answer.joints);
    }
  } catch (error) {
    showError(errorBox, error);
  }
}
window.brassTarget = target;  // for tests: await brassTarget(x, y, "position")

// --- planning --------------------------------------------------------------------------
$("plan").addEventListener("click", async () => {
  const out = $("plan-status");
  if (!state.goal) { out.textContent = 'tick "click sets the plan\'s goal", then click a goal'; return; }
  out.textContent = "planning…";
  const obstacles = state.obstacles.map((o) => ({
    type: "box", size: [o.w, o.h, 0.4],
    pose: [[1, 0, 0, o.x], [0, 1, 0, o.y], [0, 0, 1, 0], [0, 0, 0, 1]],
  }));
  try {
    const plan = await planner.plan({
      manipulator: state.manipulator, start: state.joints, goal_joints: state.goal,
      obstacles, n_steps: 30, safety_margin: 0.02,
    });
    state.plan = plan;
    const { poses } = await kin.forwardKinematicsBatch({ manipulator: state.manipulator, joints: plan.trajectory });
    state.path = poses.map((pose) => [pose[0][3], pose[1][3]]);
    out.textContent = `${plan.status}\ncollision free: ${plan.collision_free}, goal reached: ${plan.goal_reached}\n` +
      `min distance ${plan.min_distance.toFixed(3)} m, ${plan.time_s.toFixed(2)} s, ${plan.iterations} QPs`;
    out.dataset.collisionFree = String(plan.collision_free);
    for (const joints of plan.trajectory) {  // animate
      await setJoints(joints);
      await new Promise((r) => setTimeout(r, 30));
    }
    state.goalPoints = [];
    draw();
  } catch (error) {
    out.textContent = "";
    showError(errorBox, error);
  }
});
$("clear").addEventListener("click", () => { state.obstacles = []; state.path = []; draw(); });

// --- start -----------------------------------------------------------------------------
keyField($("key"));
const select = $("robot");
select.addEventListener("change", () => chooseRobot(select.value).catch((e) => showError(errorBox, e)));
(async () => {
  try {
    const { datasets } = await request("GET", "/datasets");
    const robots = datasets.map((d) => d.name).filter((n) => n.startsWith("robots/"));
    robots.sort((a, b) => (a === "robots/PlanarArm" ? -1 : b === "robots/PlanarArm" ? 1 : a.localeCompare(b)));
    for (const name of robots) select.append(new Option(name, name));
    if (!robots.length) throw new Error("no robots/* dataset: run `python datasets/robots/recipe.py`");
    await chooseRobot(select.value);
  } catch (error) {
    showError(errorBox, error);
  }
})();

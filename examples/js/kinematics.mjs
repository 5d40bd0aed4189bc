// A Brass client in plain JavaScript: Node 18+ (built-in fetch), no packages, no numpy.
// It reads the service's own description, calls forwardKinematics in JSON (arrays are
// nested lists), shows a structured error, and makes an asynchronous call it long-polls.
//
//   node examples/js/kinematics.mjs [http://127.0.0.1:8888] [example/Kinematics]
//
// The wire format is in docs/wire-format.md.

const base = (process.argv[2] || process.env.BRASS_URL || "http://127.0.0.1:8888").replace(/\/$/, "");
const service = process.argv[3] || "example/Kinematics";
const headers = { "Content-Type": "application/json", Accept: "application/json" };
if (process.env.BRASS_API_KEY) headers.Authorization = `Bearer ${process.env.BRASS_API_KEY}`;

class BrassError extends Error {
  constructor(status, error) {
    super(`${error.type} (${status}): ${error.message}`);
    this.status = status;
    this.type = error.type;
    this.field = error.field;
  }
}

async function request(method, path, body) {
  const response = await fetch(base + path, {
    method,
    headers,
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  const answer = await response.json();
  if (!response.ok) throw new BrassError(response.status, answer.error);
  return answer;
}

// One synchronous call: inputs by name, datasets as query parameters.
function call(method, inputs, bindings = {}) {
  const query = new URLSearchParams(bindings).toString();
  return request("POST", `/services/${service}/${method}${query ? "?" + query : ""}`, inputs);
}

// An asynchronous call: its id at once, then GET /calls/{id}?wait_s= until it is over.
async function callAsync(method, inputs, bindings = {}) {
  const query = new URLSearchParams({ ...bindings, async: "1" }).toString();
  const { call_id } = await request("POST", `/services/${service}/${method}?${query}`, inputs);
  for (;;) {
    const state = await request("GET", `/calls/${call_id}?wait_s=30`);
    if (state.status === "done") return state.outputs;
    if (state.status === "failed" || state.status === "cancelled") {
      throw new BrassError(state.error.status || 500, state.error);
    }
  }
}

const described = await request("GET", `/services/${service}`);
const fk = described.methods.forwardKinematics;
console.log(`${described.name}@${described.version}: forwardKinematics(${fk.inputs.map((i) => i.name).join(", ")})`);

const robot = { robot: "robots/PR2" };
const joints = [0.1, 0.2, -0.3, -0.5, 0.4, -0.2, 0.3];
const { pose } = await call("forwardKinematics", { manipulator: "rightarm", joints }, robot);
const position = pose.slice(0, 3).map((row) => row[3]);
console.log(`pose of rightarm: position ${position.map((x) => x.toFixed(4)).join(" ")}`);

const batch = await callAsync("forwardKinematicsBatch", { manipulator: "rightarm", joints: [joints, joints] }, robot);
const gap = Math.max(...batch.poses[0].flat().map((x, i) => Math.abs(x - pose.flat()[i])));
console.log(`async batch: ${batch.poses.length} poses, equal to the first: ${gap < 1e-9}`);

try {
  await call("forwardKinematics", { manipulator: "rightarm", joints: [0, 0] }, robot);
} catch (error) {
  if (!(error instanceof BrassError)) throw error;
  console.log(`refused as expected: ${error.type} on field ${error.field}`);
}
console.log(JSON.stringify({ position }));

// A dependency-free Node.js (>= 18) client of the DPN reward service over HTTP (JSON encoding).
//
//   node clients/js/reward_client.mjs http://127.0.0.1:8000 reacher goal.png obs1.png obs2.png
//
// Registers goal.png as goal "js-demo", then prints the rewards of the observation PNGs against it.
// Images are sent as base64 PNG strings (docs/wire.md); the server answers JSON naming the version.
import { readFile } from "node:fs/promises";

async function call(base, method, path, body) {
  const response = await fetch(new URL(path, base), {
    method,
    headers: { "Content-Type": "application/json" },
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  const text = await response.text();
  const data = text ? JSON.parse(text) : {};
  if (!response.ok) {
    // The service always says what is wrong in "detail".
    throw new Error(`${method} ${path}: ${response.status} ${data.detail ?? text}`);
  }
  return data;
}

export async function putGoal(base, goalId, pngBase64) {
  return call(base, "PUT", `/v1/goals/${encodeURIComponent(goalId)}`, { image: pngBase64 });
}

export async function reward(base, model, goalId, pngsBase64) {
  return call(base, "POST", "/v1/reward", { images: pngsBase64, goal_id: goalId, model });
}

async function main() {
  const [base, model, goalPath, ...observationPaths] = process.argv.slice(2);
  if (!base || !model || !goalPath || observationPaths.length === 0) {
    console.error("usage: node reward_client.mjs URL MODEL GOAL.png OBS.png [OBS.png ...]");
    process.exit(2);
  }
  const b64 = async (path) => (await readFile(path)).toString("base64");
  await putGoal(base, "js-demo", await b64(goalPath));
  const result = await reward(base, model, "js-demo", await Promise.all(observationPaths.map(b64)));
  console.log(JSON.stringify({ model: result.model, version: result.version, rewards: result.rewards }));
}

if (import.meta.url === `file://${process.argv[1]}`) {
  main().catch((error) => {
    console.error(error.message);
    process.exit(1);
  });
}

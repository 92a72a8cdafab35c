"use strict";
// Inspect: POST /v1/reward for the reward and distance, POST /v1/points for where the encoder looks
// in both images, GET /v1/frames for held-out frames of --inspect-data.
const { api, el, svg, guarded, fixed, data } = DPN;
let models = [];
let frameCount = 0;

const selected = () => models.find((m) => m.name === document.getElementById("model").value);
const activeVersion = (model) => model?.versions.find((v) => v.active);
const modelQuery = () => `model=${encodeURIComponent(document.getElementById("model").value)}`;

async function loadChoices() {
  const [list, { goals }] = await Promise.all([api("GET", "/v1/models"), api("GET", "/v1/goals")]);
  models = list.models;
  const modelSelect = document.getElementById("model");
  modelSelect.replaceChildren(...models.map((m) => {
    const size = activeVersion(m)?.manifest?.input?.image_size;
    return el("option", { value: m.name, text: `${m.name} · version ${m.active ?? "none"}${size ? ` · ${size}x${size}` : ""}` });
  }));
  document.getElementById("goal").replaceChildren(...(goals.length
    ? goals.map((g) => el("option", { value: g.goal_id, text: `${g.goal_id} (${g.width}x${g.height})` }))
    : [el("option", { value: "", text: "no goals registered: add one on the Goals page" })]));
  await loadFrames();
}

async function loadFrames() {
  const info = document.getElementById("frames-info");
  const radio = document.getElementById("source-frame");
  if (data().inspectData !== "1") {
    radio.disabled = true;
    info.textContent = "held-out frames need a dataset: start the service with --inspect-data <folder>";
    return;
  }
  const frames = await api("GET", `/v1/frames?${modelQuery()}`);
  frameCount = frames.count;
  document.getElementById("frame-index").max = frames.count - 1;
  const split = frames.split.from_manifest ? "the version's own split" : "the trainer's default split";
  const trained = frames.trained_on === null ? "" : frames.trained_on ? ", the version's training data" : ", not the data this version was trained on";
  info.textContent = `${frames.count} frames of ${frames.episodes.length} held-out episodes of ${frames.dataset} (${split}${trained})`;
  radio.checked = true;
}

function step(by) {
  const input = document.getElementById("frame-index");
  input.value = Math.min(Math.max(0, Number(input.value) + by), Math.max(0, frameCount - 1));
  document.getElementById("source-frame").checked = true;
}

async function observation(model) {
  const size = activeVersion(model)?.manifest?.input?.image_size;
  if (document.getElementById("source-frame").checked) {
    const index = Number(document.getElementById("frame-index").value);
    const frame = await api("GET", `/v1/frames/${index}?${modelQuery()}`);
    return { png: frame.image, label: `held-out frame ${frame.index} (episode ${frame.episode}, step ${frame.step})` };
  }
  const file = document.getElementById("obs-file").files[0];
  if (!file) throw new Error("choose an observation: upload an image, or pick a held-out frame");
  const { png } = await PNG.fromFile(file, size);
  return { png, label: `${file.name}, scaled to ${size}x${size}` };
}

function huber(x, delta) { const a = Math.abs(x); return a <= delta ? 0.5 * x * x : delta * a - 0.5 * delta * delta; }
const colour = (i, n) => `hsl(${Math.round((360 * i) / Math.max(n, 1))}, 85%, 50%)`;

function stage(id, png, points, weights) {
  const box = document.getElementById(id);
  const image = el("img", { src: PNG.dataUrl(png), alt: id.replace("-stage", "") });
  const layer = svg("svg", { viewBox: "0 0 100 100", class: "points", preserveAspectRatio: "none" });
  const top = weights ? Math.max(...weights.map(Math.abs), 1e-9) : 1;
  (points || []).forEach((p, i) => {
    if (!p) return; // weight 0: not in the distance, nowhere to draw
    const w = weights ? Math.abs(weights[i]) / top : 1;
    const circle = svg("circle", {
      cx: ((p[0] + 1) * 50).toFixed(2), cy: ((p[1] + 1) * 50).toFixed(2), r: (1 + 4 * w).toFixed(2),
      fill: colour(i, points.length), "data-index": i,
    });
    circle.append(svg("title", { text: `point ${i}: (${fixed(p[0])}, ${fixed(p[1])}), weight ${weights ? fixed(weights[i]) : 1}` }));
    layer.append(circle);
  });
  box.replaceChildren(image, layer);
}

function contributions(result, delta) {
  const [obs, goal] = result.points;
  const rows = obs.map((p, i) => {
    const q = goal[i], w = result.weights ? result.weights[i] : 1;
    const share = p && q ? huber(w * (p[0] - q[0]), delta) + huber(w * (p[1] - q[1]), delta) : 0;
    return { i, p, q, w, share };
  });
  const sum = rows.reduce((s, r) => s + r.share, 0) || 1;
  const xy = (p) => (p ? `(${fixed(p[0])}, ${fixed(p[1])})` : "—");
  const swatch = (i) => {
    const dot = el("span", { text: "● " });
    dot.style.color = colour(i, obs.length); // CSSOM, which the CSP allows (a style attribute it would not)
    return dot;
  };
  const body = rows.sort((a, b) => b.share - a.share).slice(0, 8).map((r) => el("tr", {},
    el("td", {}, swatch(r.i), `${r.i}`),
    el("td", { class: "num", text: fixed(r.w) }), el("td", { text: xy(r.p) }), el("td", { text: xy(r.q) }),
    el("td", { class: "num", text: `${fixed((100 * r.share) / sum, 1)} %` })));
  document.querySelector("#contributions tbody").replaceChildren(...body);
}

async function inspect() {
  const model = selected();
  if (!model) throw new Error("no model is served");
  const goalId = document.getElementById("goal").value;
  if (!goalId) throw new Error("choose a goal: register one on the Goals page");
  const obs = await observation(model);
  const reward = await api("POST", "/v1/reward", { model: model.name, images: [obs.png], goal_id: goalId });
  const goal = await api("GET", `/v1/goals/${encodeURIComponent(goalId)}`);
  // Pinned to the version that computed the reward, so both figures come from one encoder.
  const points = await api("POST", "/v1/points", { model: model.name, version: reward.version, images: [obs.png, goal.image] });
  document.getElementById("reward").textContent = fixed(reward.rewards[0], 4);
  document.getElementById("distance").textContent = fixed(reward.distances[0], 4);
  document.getElementById("computed").textContent = `${reward.model} version ${reward.version}, ${reward.reward_transform} · ${obs.label} vs goal ${goalId}`;
  const manifest = model.versions.find((v) => v.version === reward.version)?.manifest || {};
  document.getElementById("shown").textContent = points.feature_points
    ? `Shown: ${points.shown}; circle size is the point's weight${points.weights ? "" : " (all weigh 1)"}.`
    : `Shown: the two images only. This version is ${points.shown}.`;
  stage("obs-stage", obs.png, points.points?.[0], points.weights);
  stage("goal-stage", goal.image, points.points?.[1], points.weights);
  document.getElementById("contrib-box").hidden = !points.feature_points;
  if (points.feature_points) contributions(points, manifest.huber_delta ?? 0.85);
  document.getElementById("result").hidden = false;
}

document.addEventListener("DOMContentLoaded", () => {
  document.getElementById("inspect-form").addEventListener("submit", guarded(inspect));
  document.getElementById("model").addEventListener("change", guarded(loadFrames));
  document.getElementById("frame-prev").addEventListener("click", () => step(-1));
  document.getElementById("frame-next").addEventListener("click", () => step(1));
  document.getElementById("frame-index").addEventListener("change", () => { document.getElementById("source-frame").checked = true; });
  guarded(loadChoices)();
});

"use strict";
// Load: the service's own Prometheus text from /metrics, read every PERIOD_S; rates and percentiles
// come from the difference between two reads. The chart is plain SVG drawn here.
const { api, el, svg, guarded, fixed } = DPN;
const PERIOD_S = 2;
const HISTORY = 90; // samples on the chart: three minutes
const TRANSPORTS = ["http", "zenoh"];
const OWN = "/metrics"; // the console's own scrapes: not load

function parse(text) {
  const samples = [];
  for (const line of text.split("\n")) {
    if (!line || line.startsWith("#")) continue;
    const match = line.match(/^([a-zA-Z_:][\w:]*)(\{(.*)\})?\s+(\S+)/);
    if (!match) continue;
    const labels = {};
    for (const [, key, value] of (match[3] || "").matchAll(/(\w+)="((?:[^"\\]|\\.)*)"/g)) labels[key] = value;
    samples.push({ name: match[1], labels, value: Number(match[4]) });
  }
  return samples;
}

// Sum of `name` over samples that `keep` accepts, grouped by `by(labels)`.
function total(samples, name, keep, by) {
  const out = new Map();
  for (const s of samples) {
    if (s.name !== name || !keep(s.labels)) continue;
    const key = by(s.labels);
    out.set(key, (out.get(key) || 0) + s.value);
  }
  return out;
}

function delta(now, before, key) { return (now.get(key) || 0) - (before?.get(key) || 0); }

// Cumulative buckets (le -> count) of the interval -> the q-quantile, interpolated in its bucket
// as Prometheus' histogram_quantile does.
function quantile(q, buckets) {
  const entries = [...buckets].map(([le, c]) => [le === "+Inf" ? Infinity : Number(le), c]).sort((a, b) => a[0] - b[0]);
  const count = entries.length ? entries[entries.length - 1][1] : 0;
  if (count <= 0) return null;
  const rank = q * count;
  let lower = 0, below = 0;
  for (const [bound, cumulative] of entries) {
    if (cumulative >= rank) {
      if (bound === Infinity) return lower;
      return lower + ((bound - lower) * (rank - below)) / Math.max(cumulative - below, 1e-12);
    }
    lower = bound;
    below = cumulative;
  }
  return lower;
}

function bucketDelta(now, before, name, keep, group) {
  const by = (l) => `${group(l)}|${l.le}`;
  const a = total(now, name, keep, by), b = before ? total(before, name, keep, by) : new Map();
  const out = new Map();
  for (const [key, value] of a) {
    const [g, le] = key.split("|");
    if (!out.has(g)) out.set(g, new Map());
    out.get(g).set(le, value - (b.get(key) || 0));
  }
  return out;
}

const ms = (seconds) => (seconds === null ? "—" : fixed(seconds * 1000, 2));
let previous = null, previousAt = 0, paused = false;
const history = [];

function cells(...values) { return values.map((v) => el("td", { class: "num", text: v })); }

function transports(now, before, dt) {
  const notOwn = (l) => l.endpoint !== OWN;
  const requests = total(now, "dpn_requests_total", notOwn, (l) => l.transport);
  const errors = total(now, "dpn_requests_total", (l) => notOwn(l) && Number(l.status) >= 400, (l) => l.transport);
  const oldRequests = before && total(before, "dpn_requests_total", notOwn, (l) => l.transport);
  const oldErrors = before && total(before, "dpn_requests_total", (l) => notOwn(l) && Number(l.status) >= 400, (l) => l.transport);
  const latency = bucketDelta(now, before, "dpn_request_latency_seconds_bucket", notOwn, (l) => l.transport);
  const rates = {};
  const rows = TRANSPORTS.map((t) => {
    const rate = before ? delta(requests, oldRequests, t) / dt : null;
    rates[t] = rate;
    const buckets = latency.get(t) || new Map();
    return el("tr", { "data-transport": t }, el("td", { text: t }),
      ...cells(fixed(rate, 1), before ? fixed(delta(errors, oldErrors, t) / dt, 2) : "—", errors.get(t) || 0,
        requests.get(t) || 0, ms(quantile(0.5, buckets)), ms(quantile(0.9, buckets)), ms(quantile(0.99, buckets))));
  });
  document.querySelector("#transports tbody").replaceChildren(...rows);
  return rates;
}

function batches(now, before, dt) {
  const all = () => true, model = (l) => l.model;
  const pick = (name) => [total(now, name, all, model), before ? total(before, name, all, model) : new Map()];
  const [imgSum, imgSumOld] = pick("dpn_batch_images_sum");
  const [passes, passesOld] = pick("dpn_batch_images_count");
  const [reqSum, reqSumOld] = pick("dpn_batch_requests_sum");
  const active = total(now, "dpn_active_version", all, model);
  const forward = bucketDelta(now, before, "dpn_forward_seconds_bucket", all, model);
  const wait = bucketDelta(now, before, "dpn_batch_wait_seconds_bucket", all, model);
  const names = [...new Set([...passes.keys(), ...active.keys()])].sort();
  const rows = names.map((m) => {
    const n = delta(passes, passesOld, m);
    return el("tr", { "data-model": m }, el("td", { text: m }),
      ...cells(before ? fixed(n / dt, 1) : "—", n ? fixed(delta(imgSum, imgSumOld, m) / n, 1) : "—",
        n ? fixed(delta(reqSum, reqSumOld, m) / n, 1) : "—", ms(quantile(0.5, forward.get(m) || new Map())),
        ms(quantile(0.5, wait.get(m) || new Map())), active.get(m) ?? "—"));
  });
  document.querySelector("#batches tbody").replaceChildren(...rows);
}

function gauges(now) {
  const one = (name) => total(now, name, () => true, () => "").get("") ?? 0;
  document.getElementById("gauges").textContent = `goals ${one("dpn_goals")} · refused with 503 (overload) ${one("dpn_overloaded_total")} · ` +
    `version swaps ${one("dpn_version_swaps_total")} · versions refused at load ${one("dpn_refused_versions_total")}`;
}

function chart() {
  const W = 640, H = 180, L = 44, R = 10, T = 10, B = 22;
  // Four grid steps of 1, 2 or 5 times a power of ten, so the labels are round numbers.
  const top = Math.max(1, ...history.flatMap((h) => TRANSPORTS.map((t) => h[t] || 0)));
  const power = Math.pow(10, Math.floor(Math.log10(top / 4)));
  const gridStep = [1, 2, 5, 10].map((m) => m * power).find((s) => 4 * s >= top);
  const max = 4 * gridStep;
  const x = (i) => L + ((W - L - R) * i) / (HISTORY - 1);
  const y = (v) => T + (H - T - B) * (1 - v / max);
  const root = svg("svg", { viewBox: `0 0 ${W} ${H}`, width: W, height: H, role: "img", "aria-label": "requests per second" });
  for (let i = 0; i <= 4; i++) {
    const v = (max * i) / 4;
    root.append(svg("line", { class: "grid", x1: L, x2: W - R, y1: y(v), y2: y(v) }));
    root.append(svg("text", { x: L - 4, y: y(v) + 4, "text-anchor": "end", text: fixed(v, gridStep < 1 ? 1 : 0) }));
  }
  root.append(svg("line", { class: "axis", x1: L, x2: L, y1: T, y2: H - B }));
  root.append(svg("text", { x: L, y: H - 6, text: `${HISTORY * PERIOD_S} s ago` }));
  root.append(svg("text", { x: W - R, y: H - 6, "text-anchor": "end", text: "now" }));
  const offset = HISTORY - history.length;
  for (const t of TRANSPORTS) {
    const points = history.map((h, i) => `${x(offset + i).toFixed(1)},${y(h[t] || 0).toFixed(1)}`).join(" ");
    if (history.length) root.append(svg("polyline", { class: `series-${t}`, "data-transport": t, points }));
  }
  const legend = el("p", {}, ...TRANSPORTS.map((t) => el("span", { class: `legend-${t}`, text: `■ ${t}  ` })));
  document.getElementById("chart").replaceChildren(root, legend);
}

async function scrape() {
  if (paused) return;
  const text = await api("GET", "/metrics", undefined, { text: true });
  const now = parse(text), at = performance.now();
  const dt = previous ? (at - previousAt) / 1000 : 0;
  const rates = transports(now, previous, dt);
  batches(now, previous, dt);
  gauges(now);
  if (previous) {
    history.push(rates);
    if (history.length > HISTORY) history.shift();
  }
  chart();
  previous = now;
  previousAt = at;
  document.getElementById("updated").textContent = `read at ${new Date().toLocaleTimeString()}`;
}

document.addEventListener("DOMContentLoaded", () => {
  document.getElementById("period").textContent = PERIOD_S;
  const button = document.getElementById("pause");
  button.addEventListener("click", () => { paused = !paused; button.textContent = paused ? "Resume" : "Pause"; });
  const tick = guarded(scrape);
  tick();
  setInterval(tick, PERIOD_S * 1000);
});

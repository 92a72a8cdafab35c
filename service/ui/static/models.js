"use strict";
// Models: GET /v1/models, and POST /v1/models/{name}/activate (admin) for a switch or a rollback.
const { api, el, guarded, notice } = DPN;

function short(value, length = 12) {
  return typeof value === "string" && value.length > length ? `${value.slice(0, length)}…` : value ?? "—";
}

function figures(metrics) {
  const entries = Object.entries(metrics || {});
  if (!entries.length) return "—";
  return entries.map(([key, value]) => `${key} ${Number(value).toPrecision(4)}`).join(", ");
}

function actionButton(model, version) {
  if (version.active || !version.present) return null;
  let label = `Activate ${version.version}`;
  if (version.refused) label = `Retry ${version.version}`;
  else if (model.active !== null && version.version < model.active) label = `Roll back to ${version.version}`;
  return el("button", {
    type: "button", class: "activate", "data-model": model.name, "data-version": version.version, text: label,
    onclick: guarded(async () => {
      const path = `/v1/models/${encodeURIComponent(model.name)}/activate`;
      const info = await api("POST", path, { version: version.version }, { admin: true });
      await load();
      notice(`${info.name}: version ${info.active} is active`);
    }),
  });
}

// The training_config fields an operator compares between versions (the manifest has them all).
const TRAINING_KEYS = ["preset", "steps", "batch_size", "horizon", "lr", "seed", "split_seed", "val_fraction"];
const COLUMNS = ["version", "state", "refused because", "method", "precision", "created", "steps",
  "dataset", "training", "validation", ""];

function training(config) {
  const shown = TRAINING_KEYS.filter((k) => config && config[k] !== undefined && config[k] !== null);
  return shown.length ? shown.map((k) => `${k} ${config[k]}`).join(", ") : "—";
}

function versionRows(model, version) {
  const manifest = version.manifest || {};
  const tags = el("td", {},
    version.active ? el("span", { class: "tag active", text: "active" }) : null,
    version.loaded ? el("span", { class: "tag", text: "loaded" }) : null,
    version.present ? null : el("span", { class: "tag", text: "gone from the repository" }),
    version.refused ? el("span", { class: "tag refused", text: "refused" }) : null);
  // The whole manifest in a row of its own under the version's, opened on demand.
  const full = el("tr", { class: "manifest", "data-version": version.version, hidden: true },
    el("td", { colspan: COLUMNS.length }, el("pre", { text: JSON.stringify(version.manifest, null, 2) })));
  const toggle = el("button", {
    type: "button", class: "manifest-toggle", text: "manifest", disabled: !version.manifest,
    onclick: () => { full.hidden = !full.hidden; },
  });
  const bf16 = version.bf16_error != null ? ` (bf16 error ${version.bf16_error.toFixed(3)})` : "";
  const row = el("tr", { class: version.active ? "active" : "", "data-version": version.version },
    el("td", { class: "num", text: version.version }),
    tags,
    el("td", { class: "refusal", text: version.refused || "" }),
    el("td", { text: manifest.method ?? "—" }),
    el("td", { text: `${version.precision ?? "—"}${bf16}` }),
    el("td", { text: manifest.created_at ?? "—" }),
    el("td", { class: "num", text: manifest.steps_trained ?? "—" }),
    el("td", { title: manifest.dataset_fingerprint || "", text: short(manifest.dataset_fingerprint) }),
    el("td", { class: "wide", text: training(manifest.training_config) }),
    el("td", { text: figures(manifest.validation_metrics) }),
    el("td", {}, actionButton(model, version), " ", toggle));
  return [row, full];
}

function modelSection(model, list) {
  const head = el("tr", {}, ...COLUMNS.map((t) => el("th", { text: t })));
  const rows = [...model.versions].sort((a, b) => b.version - a.version).flatMap((v) => versionRows(model, v));
  const size = model.versions.find((v) => v.active)?.manifest?.input?.image_size;
  return el("section", { class: "model", "data-model": model.name },
    el("h2", { text: `${model.name}${model.name === list.default ? " (default)" : ""}` }),
    el("p", { class: "muted", text: `active version ${model.active ?? "none"}${size ? ` · ${size}x${size} RGB input` : ""}` }),
    el("table", {}, el("thead", {}, head), el("tbody", {}, ...rows)));
}

async function load() {
  const list = await api("GET", "/v1/models");
  const box = document.getElementById("models");
  box.replaceChildren(...(list.models.length ? list.models.map((m) => modelSection(m, list))
    : [el("p", { class: "muted", text: "No model is served yet (is the repository empty?)" })]));
}

document.addEventListener("DOMContentLoaded", () => {
  document.getElementById("refresh").addEventListener("click", guarded(load));
  guarded(load)();
});

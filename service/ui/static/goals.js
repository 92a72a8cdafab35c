"use strict";
// Goals: GET /v1/goals (+ each image for its thumbnail), PUT and DELETE /v1/goals/{goal_id}.
const { api, el, guarded, notice, data } = DPN;
const goalPath = (id) => `/v1/goals/${encodeURIComponent(id)}`;
// Goal writes carry the token only where the server asks for it (admin_goal_writes).
const writeOptions = () => ({ admin: data().goalWritesAdmin === "1" });

function card(goal) {
  const image = el("img", { alt: `goal ${goal.goal_id}`, width: 144, height: 144 });
  api("GET", goalPath(goal.goal_id)).then((full) => { image.src = PNG.dataUrl(full.image); })
    .catch(() => { image.alt = "image unavailable"; });
  return el("div", { class: "goal", "data-goal": goal.goal_id }, image,
    el("div", { class: "id", text: goal.goal_id }),
    el("div", { class: "muted", text: `${goal.width}x${goal.height} · revision ${goal.revision}` }),
    el("div", { class: "muted", text: goal.updated_at }),
    el("button", {
      type: "button", class: "delete", text: "Delete",
      onclick: guarded(async () => {
        await api("DELETE", goalPath(goal.goal_id), undefined, writeOptions());
        await load();
        notice(`goal ${goal.goal_id} deleted`);
      }),
    }));
}

async function load() {
  const { goals } = await api("GET", "/v1/goals");
  const box = document.getElementById("goals");
  box.replaceChildren(...(goals.length ? goals.map(card) : [el("p", { class: "muted", text: "No goals are registered." })]));
}

async function sizes() {
  const list = await api("GET", "/v1/models");
  const found = new Set();
  for (const model of list.models) {
    for (const version of model.versions) {
      const size = version.manifest?.input?.image_size;
      if (version.active && size) found.add(size);
    }
  }
  const select = document.getElementById("goal-size");
  select.replaceChildren(...[...found].sort((a, b) => a - b).map((s) => el("option", { value: s, text: `${s}x${s}` })));
  if (!found.size) document.getElementById("goal-resize").checked = false;
}

async function register() {
  const id = document.getElementById("goal-id").value;
  const file = document.getElementById("goal-file").files[0];
  if (!file) throw new Error("choose an image file first");
  const resize = document.getElementById("goal-resize").checked;
  const size = resize ? Number(document.getElementById("goal-size").value) || undefined : undefined;
  const { png } = await PNG.fromFile(file, size);
  const goal = await api("PUT", goalPath(id), { image: png }, writeOptions());
  await load();
  notice(`goal ${goal.goal_id} registered (${goal.width}x${goal.height}, revision ${goal.revision})`);
}

document.addEventListener("DOMContentLoaded", () => {
  document.getElementById("refresh").addEventListener("click", guarded(load));
  document.getElementById("goal-form").addEventListener("submit", guarded(register));
  guarded(async () => { await Promise.all([load(), sizes()]); })();
});

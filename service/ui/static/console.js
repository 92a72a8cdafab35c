"use strict";
// What every console page shares: calls to the /v1 API, the admin token, and messages in the page.
// Text from the service (goal ids, manifests, error details) is only ever set as textContent, never
// parsed as HTML, so it cannot become markup or script (and the CSP runs no inline script anyway).

const DPN = (() => {
  // sessionStorage: the token lives as long as this tab, is never written into a URL, a cookie or
  // a log line, and is sent only on admin calls, as the API's Authorization: Bearer header.
  const TOKEN_KEY = "dpn-admin-token";
  const token = () => sessionStorage.getItem(TOKEN_KEY);

  function el(tag, attrs = {}, ...children) {
    const node = document.createElement(tag);
    for (const [key, value] of Object.entries(attrs)) {
      if (value === undefined || value === null || value === false) continue;
      if (key === "class") node.className = value;
      else if (key === "text") node.textContent = value;
      else if (key.startsWith("on")) node.addEventListener(key.slice(2), value);
      else node.setAttribute(key, value === true ? "" : String(value));
    }
    for (const child of children) {
      if (child === undefined || child === null) continue;
      node.append(child instanceof Node ? child : document.createTextNode(String(child)));
    }
    return node;
  }

  function svg(tag, attrs = {}) {
    const node = document.createElementNS("http://www.w3.org/2000/svg", tag);
    for (const [key, value] of Object.entries(attrs)) {
      if (key === "text") node.textContent = value;
      else node.setAttribute(key, String(value));
    }
    return node;
  }

  function showError(error) {
    const box = document.getElementById("error");
    box.textContent = error && error.message ? error.message : String(error);
    box.hidden = false;
  }

  function clearMessages() {
    for (const id of ["error", "notice"]) {
      const box = document.getElementById(id);
      box.hidden = true;
      box.textContent = "";
    }
  }

  function notice(text) {
    const box = document.getElementById("notice");
    box.textContent = text;
    box.hidden = false;
  }

  // One call to the service. `admin`: send the token (admin calls, and goal writes where the server
  // asks for it). A non-2xx answer throws the API's own {"detail"} message, cut short.
  async function api(method, path, body, { admin = false, text = false } = {}) {
    const headers = { Accept: text ? "text/plain" : "application/json" };
    if (body !== undefined) headers["Content-Type"] = "application/json";
    if (admin && token()) headers.Authorization = `Bearer ${token()}`;
    let response;
    try {
      response = await fetch(path, {
        method, headers, cache: "no-store", credentials: "omit",
        body: body === undefined ? undefined : JSON.stringify(body),
      });
    } catch (error) {
      throw new Error(`${method} ${path}: the service did not answer (${error.message})`);
    }
    const raw = await response.text();
    if (!response.ok) {
      let detail = raw;
      try { detail = JSON.parse(raw).detail ?? raw; } catch (_) { /* not JSON: shown as text */ }
      if (typeof detail !== "string") detail = JSON.stringify(detail);
      let hint = "";
      if (response.status === 401) hint = admin && token() ? " (is the token right?)" : " (enter the admin token above)";
      throw new Error(`${method} ${path}: ${response.status} ${detail.slice(0, 600)}${hint}`);
    }
    return text ? raw : JSON.parse(raw);
  }

  // Runs an action with its errors shown in the page (never thrown to the console as a trace).
  function guarded(action) {
    return async (event) => {
      if (event && event.preventDefault) event.preventDefault();
      clearMessages();
      try { await action(event); } catch (error) { showError(error); }
    };
  }

  function showTokenState() {
    const state = document.getElementById("token-state");
    state.textContent = token() ? "token set for this tab" : "no token";
  }

  function setUpToken() {
    const form = document.getElementById("token-form");
    const input = document.getElementById("token");
    form.addEventListener("submit", (event) => {
      event.preventDefault();
      const value = input.value.trim();
      input.value = "";
      if (value) sessionStorage.setItem(TOKEN_KEY, value);
      showTokenState();
    });
    document.getElementById("token-forget").addEventListener("click", () => {
      sessionStorage.removeItem(TOKEN_KEY);
      showTokenState();
    });
    showTokenState();
  }

  function fixed(value, digits = 3) {
    return value === null || value === undefined || Number.isNaN(value) ? "—" : Number(value).toFixed(digits);
  }

  window.addEventListener("unhandledrejection", (event) => showError(event.reason));
  window.addEventListener("error", (event) => showError(event.message));
  document.addEventListener("DOMContentLoaded", setUpToken);
  return { api, el, svg, guarded, showError, clearMessages, notice, token, fixed, data: () => document.body.dataset };
})();

/* Shared by every page: the API helper (session cookie, 401 -> /login), field errors, the idle logout. */
(function () {
  "use strict";
  const config = JSON.parse(document.getElementById("vpr-config").textContent);
  const page = document.body.dataset.page;

  class ApiError extends Error {
    constructor(status, body) {
      const error = (body && body.error) || {};
      super(error.message || ("HTTP " + status));
      this.status = status; this.code = error.code || ""; this.field = error.field || "";
    }
  }

  function toLogin(reason) {
    const next = location.pathname + location.search;
    const query = new URLSearchParams();
    if (reason) query.set("reason", reason);
    if (page !== "/login" && next !== "/") query.set("next", next);
    location.assign("/login" + (query.toString() ? "?" + query : ""));
  }

  async function api(path, options) {
    options = Object.assign({credentials: "same-origin", headers: {}}, options || {});
    if (options.json !== undefined) {
      options.body = JSON.stringify(options.json);
      options.headers["Content-Type"] = "application/json";
      delete options.json;
    }
    options.headers["Accept"] = "application/json";
    const response = await fetch(path, options);
    lastRequest = Date.now();
    if (response.status === 204) return null;
    let body = null;
    try { body = await response.json(); } catch (e) { body = null; }
    if (!response.ok) {
      if (response.status === 401 && page !== "/login" && !options.noRedirect) {
        toLogin("expired");
        throw new ApiError(401, body);
      }
      throw new ApiError(response.status, body);
    }
    return body;
  }

  /* Errors: the element [data-error-for=<field>] inside the form, else the form's general one. */
  function clearErrors(form) {
    form.querySelectorAll("[data-error-for]").forEach(function (el) { el.textContent = ""; });
    form.querySelectorAll("[aria-invalid]").forEach(function (el) { el.removeAttribute("aria-invalid"); });
  }
  function showError(form, error) {
    const field = error.field || "";
    let target = form.querySelector('[data-error-for="' + CSS.escape(field) + '"]');
    if (!target) target = form.querySelector('[data-error-for=""]');
    if (target) target.textContent = error.message;
    const input = field && form.querySelector('[name="' + CSS.escape(field) + '"]');
    if (input && target && target.dataset.errorFor === field) { input.setAttribute("aria-invalid", "true"); input.focus(); }
  }

  function el(tag, attrs, children) {
    const node = document.createElement(tag);
    Object.entries(attrs || {}).forEach(function ([key, value]) {
      if (value === undefined || value === null || value === false) return;
      if (key === "text") node.textContent = value;
      else if (key.startsWith("on")) node.addEventListener(key.slice(2), value);
      else node.setAttribute(key, value === true ? "" : value);
    });
    (children || []).forEach(function (child) {
      node.append(child instanceof Node ? child : document.createTextNode(String(child)));
    });
    return node;
  }
  function when(iso) { return iso ? iso.replace("T", " ").replace(/\.\d+Z?$|Z$/, "") : "—"; }
  function searchRow(s) {
    const top = (s.top_prediction || []).filter(Boolean)[0];
    const files = ((s.parameters || {}).files || []).join(", ");
    return el("tr", {}, [el("td", {text: when(s.created_at)}), el("td", {text: s.num_queries}),
      el("td", {text: files || "—"}),
      el("td", {text: top ? top.city + " " + top.lat.toFixed(5) + ", " + top.lng.toFixed(5) + " (" + top.confidence + "%)" : "—"}),
      el("td", {text: s.status + (s.error ? ": " + s.error : "")}), el("td", {text: Math.round(s.latency_ms) + " ms"})]);
  }

  /* Idle logout: no keyboard, pointer or touch activity for idleTimeoutS -> log out; warn warnBeforeS before.
     Activity keeps the server session alive with a light request at most once a minute. */
  let lastActivity = Date.now();
  let lastRequest = Date.now();
  let loggedOut = false;
  function activity() {
    lastActivity = Date.now();
    const warning = document.getElementById("idle-warning");
    if (warning && !warning.hidden) warning.hidden = true;
    if (page !== "/login" && Date.now() - lastRequest > 60000) {
      lastRequest = Date.now();
      api("/api/v1/me").catch(function () {});
    }
  }
  async function logout(reason) {
    if (loggedOut) return;
    loggedOut = true;
    try { await fetch("/api/v1/auth/logout", {method: "POST", credentials: "same-origin"}); } catch (e) { /* gone */ }
    toLogin(reason);
  }
  function idleTick() {
    if (page === "/login" || loggedOut) return;
    const idle = (Date.now() - lastActivity) / 1000;
    const left = config.idleTimeoutS - idle;
    const warning = document.getElementById("idle-warning");
    if (left <= 0) { logout("idle"); return; }
    if (left <= config.warnBeforeS) {
      document.getElementById("idle-seconds").textContent = String(Math.ceil(left));
      if (warning.hidden) { warning.hidden = false; document.getElementById("idle-stay").focus(); }
    }
  }
  ["keydown", "pointerdown", "touchstart", "wheel"].forEach(function (name) {
    document.addEventListener(name, activity, {passive: true, capture: true});
  });
  setInterval(idleTick, 1000);

  let mePromise = null;
  function me() {
    if (!mePromise) mePromise = api("/api/v1/me");
    return mePromise;
  }

  document.addEventListener("DOMContentLoaded", function () {
    const stay = document.getElementById("idle-stay");
    if (stay) stay.addEventListener("click", function () { lastRequest = 0; activity(); });
    const out = document.getElementById("logout");
    if (out) out.addEventListener("click", function () { logout("logout"); });
    if (page !== "/login") {
      me().then(function (user) {
        document.getElementById("whoami").textContent = user.username + " (" + user.role + ")";
        document.querySelectorAll(".admin-only").forEach(function (n) { n.hidden = user.role !== "admin"; });
      }).catch(function () {});
    }
  });

  window.VPR = {config, api, ApiError, clearErrors, showError, el, when, searchRow, me, logout,
                /* for tests and scripts that keep the page busy (a running search) */
                touch: activity};
})();

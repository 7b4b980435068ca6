(function () {
  "use strict";
  const el = VPR.el;
  const pageError = document.getElementById("admin-error");
  const usersBody = document.querySelector("#users tbody");
  let current = null;
  VPR.me().then(function (me) {
    if (me.role !== "admin") {
      pageError.textContent = "This page needs the admin role.";
      document.querySelectorAll("main section").forEach(function (s) { s.hidden = true; });
    } else loadUsers();
  }).catch(function () {});

  async function loadUsers() {
    const data = await VPR.api("/api/v1/admin/users");
    usersBody.replaceChildren();
    data.users.forEach(function (u) {
      const toggle = el("button", {type: "button", class: "secondary", text: u.disabled ? "Enable" : "Disable",
        "aria-label": (u.disabled ? "Enable " : "Disable ") + u.username, onclick: async function () {
          try { await VPR.api("/api/v1/admin/users/" + u.id + (u.disabled ? "/enable" : "/disable"), {method: "POST"});
                await loadUsers(); }
          catch (error) { pageError.textContent = error.message; }
        }});
      const open = el("button", {type: "button", text: "Details", "aria-label": "Details of " + u.username,
                                 onclick: function () { openUser(u); }});
      usersBody.append(el("tr", {"data-user": u.username}, [el("th", {scope: "row", text: u.username}), el("td", {text: u.role}),
        el("td", {text: u.disabled ? "disabled" : "active"}), el("td", {text: u.active_sessions}),
        el("td", {text: u.active_keys}), el("td", {class: "actions-cell"}, [open, toggle])]));
    });
  }

  async function openUser(u) {
    current = u;
    const detail = document.getElementById("detail");
    detail.hidden = false;
    const title = document.getElementById("detail-title");
    title.textContent = "User " + u.username;
    document.getElementById("reset-done").hidden = true;
    document.getElementById("user-new-key").hidden = true;  // another user's new key is never left on show
    await Promise.all([loadKeys(), loadSearches()]);
    title.focus();
  }
  async function loadKeys() {
    const data = await VPR.api("/api/v1/admin/users/" + current.id + "/keys");
    VPRKeys.fill(document.querySelector("#user-keys tbody"), data.keys,
                 function (id) { return "/api/v1/admin/keys/" + id; }, async function () { await loadKeys(); await loadUsers(); });
  }
  async function loadSearches() {
    const data = await VPR.api("/api/v1/admin/users/" + current.id + "/searches?limit=10");
    const body = document.querySelector("#user-searches tbody");
    body.replaceChildren();
    if (!data.searches.length) body.append(el("tr", {}, [el("td", {colspan: 6, text: "No searches yet."})]));
    data.searches.forEach(function (s) { body.append(VPR.searchRow(s)); });
  }

  VPRKeys.createOnSubmit(document.getElementById("user-key-form"),
                         function () { return "/api/v1/admin/users/" + current.id + "/keys"; },
                         document.getElementById("user-new-key"), async function () { await loadKeys(); await loadUsers(); });

  const reset = document.getElementById("reset-form");
  reset.addEventListener("submit", async function (event) {
    event.preventDefault();
    VPR.clearErrors(reset);
    try {
      await VPR.api("/api/v1/admin/users/" + current.id + "/password", {method: "POST", json: {password: reset.password.value}});
      reset.reset();
      const done = document.getElementById("reset-done");
      done.textContent = "Password of " + current.username + " reset; their sessions have ended."; done.hidden = false;
    } catch (error) { VPR.showError(reset, error); }
  });

  const form = document.getElementById("user-form");
  form.addEventListener("submit", async function (event) {
    event.preventDefault();
    VPR.clearErrors(form);
    const created = document.getElementById("user-created");
    created.hidden = true;
    try {
      const user = await VPR.api("/api/v1/admin/users", {method: "POST", json: {username: form.username.value.trim(),
                                 password: form.password.value, role: form.role.value}});
      form.reset();
      created.textContent = "Created " + user.role + " " + user.username + "."; created.hidden = false;
      await loadUsers();
    } catch (error) { VPR.showError(form, error); }
  });
})();

/* API key tables (own keys, or a user's keys for an admin): list, revoke; "shown once" for a new key. */
(function () {
  "use strict";
  const el = VPR.el;
  function fill(tbody, keys, revokePath, reload) {
    tbody.replaceChildren();
    if (!keys.length) tbody.append(el("tr", {}, [el("td", {colspan: 6, text: "No keys."})]));
    keys.forEach(function (k) {
      const action = k.revoked ? el("span", {text: "—"}) : el("button", {type: "button", class: "secondary",
        "aria-label": "Revoke key " + k.name + " (" + k.prefix + ")", text: "Revoke", onclick: async function (e) {
          e.target.disabled = true;
          try { await VPR.api(revokePath(k.id), {method: "DELETE"}); await reload(); }
          catch (error) { e.target.disabled = false; e.target.after(el("span", {class: "error", text: " " + error.message})); }
        }});
      tbody.append(el("tr", {"data-key-id": k.id}, [el("td", {text: k.name}), el("td", {}, [el("code", {text: k.prefix})]),
        el("td", {text: VPR.when(k.created_at)}), el("td", {text: VPR.when(k.last_used_at)}),
        el("td", {text: k.revoked ? "revoked " + VPR.when(k.revoked_at) : "active"}), el("td", {}, [action])]));
    });
  }
  function showOnce(box, created) {
    box.replaceChildren(
      el("p", {}, ["New key “" + created.name + "”. Copy it now: it is shown only once."]),
      el("label", {for: "new-key-value", text: "API key"}),
      el("input", {id: "new-key-value", readonly: true, value: created.key, class: "key-value"}),
      el("button", {type: "button", class: "secondary", text: "Copy", onclick: function () {
        const field = document.getElementById("new-key-value"); field.select();
        if (navigator.clipboard) navigator.clipboard.writeText(field.value).catch(function () {});
      }}));
    box.hidden = false;
    document.getElementById("new-key-value").focus();
  }
  // A "create key" form: POST {name} to path() (read at submit: the admin page's user changes), show the
  // new key once in box, then reload the tables.
  function createOnSubmit(form, path, box, reload) {
    form.addEventListener("submit", async function (event) {
      event.preventDefault();
      VPR.clearErrors(form);
      try {
        const created = await VPR.api(path(), {method: "POST", json: {name: form.name.value || "key"}});
        showOnce(box, created);
        await reload();
      } catch (error) { VPR.showError(form, error); }
    });
  }
  window.VPRKeys = {fill: fill, showOnce: showOnce, createOnSubmit: createOnSubmit};
})();

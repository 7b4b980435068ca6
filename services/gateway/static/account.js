(function () {
  "use strict";
  const pw = document.getElementById("password-form");
  pw.addEventListener("submit", async function (event) {
    event.preventDefault();
    VPR.clearErrors(pw);
    const done = document.getElementById("password-done");
    done.hidden = true;
    try {
      await VPR.api("/api/v1/me/password", {method: "POST", json: {current_password: pw.current_password.value,
                                                                    new_password: pw.new_password.value}});
      pw.reset();
      done.textContent = "Password changed. Your sessions have ended: log in again with the new password.";
      done.hidden = false;
      setTimeout(function () { location.assign("/login?reason=expired"); }, 2500);
    } catch (error) { VPR.showError(pw, error); }
  });
  const tbody = document.querySelector("#my-keys tbody");
  async function reload() {
    const data = await VPR.api("/api/v1/me/keys");
    VPRKeys.fill(tbody, data.keys, function (id) { return "/api/v1/me/keys/" + id; }, reload);
  }
  reload().catch(function () {});
  VPRKeys.createOnSubmit(document.getElementById("key-form"), function () { return "/api/v1/me/keys"; },
                         document.getElementById("new-key"), reload);
})();

(function () {
  "use strict";
  const params = new URLSearchParams(location.search);
  const notice = document.getElementById("login-notice");
  const reasons = {idle: "You were logged out after 5 minutes of inactivity.",
                   expired: "Your session has ended; please log in again.", logout: "You are logged out."};
  if (reasons[params.get("reason")]) { notice.textContent = reasons[params.get("reason")]; notice.hidden = false; }
  const form = document.getElementById("login-form");
  document.getElementById("username").focus();
  form.addEventListener("submit", async function (event) {
    event.preventDefault();
    VPR.clearErrors(form);
    const username = form.username.value.trim(), password = form.password.value;
    if (!username) return VPR.showError(form, {field: "username", message: "Enter your username."});
    if (!password) return VPR.showError(form, {field: "password", message: "Enter your password."});
    try {
      await VPR.api("/api/v1/auth/login", {method: "POST", json: {username, password}});
      const next = params.get("next");
      location.assign(next && next.startsWith("/") && !next.startsWith("//") ? next : "/");
    } catch (error) {
      if (error.status === 401 || error.status === 403) error.field = "password";
      VPR.showError(form, error);
    }
  });
})();

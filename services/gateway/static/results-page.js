/* /results?job=<id>: a finished search job's results, again (query images only when they were saved). */
(function () {
  "use strict";
  const job = new URLSearchParams(location.search).get("job");
  const body = document.getElementById("results-body");
  const error = document.getElementById("results-error");
  if (!job) { body.textContent = "No search given: start one on the Search page."; return; }
  VPR.api("/api/v1/search/jobs/" + encodeURIComponent(job)).then(function (status) {
    if (status.error) error.textContent = status.error;
    return VPRResults.render(body, status.results || [], {circle: null});
  }).catch(function (e) { error.textContent = e.message; body.replaceChildren(); });
})();

/* /results?job=<id>: a finished search job's results, again (query images only when they were saved). */
(function () {
  "use strict";
  const job = new URLSearchParams(location.search).get("job");
  const body = document.getElementById("results-body");
  const error = document.getElementById("results-error");
  if (!job) { body.textContent = "No search given: start one on the Search page."; return; }
  VPR.api("/api/v1/search/jobs/" + encodeURIComponent(job)).then(function (status) {
    if (status.error) error.textContent = status.error;
    const p = status.parameters || {};
    const circle = p.center && p.radius_m ? {lat: p.center[0], lng: p.center[1], radius: p.radius_m} : null;
    return VPRResults.render(body, status.results || [], {circle: circle});
  }).catch(function (e) { error.textContent = e.message; body.replaceChildren(); });
})();

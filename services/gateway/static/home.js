(function () {
  "use strict";
  const body = document.querySelector("#recent tbody");
  VPR.api("/api/v1/me/searches?limit=10").then(function (data) {
    body.replaceChildren();
    if (!data.searches.length) body.append(VPR.el("tr", {}, [VPR.el("td", {colspan: 6, text: "No searches yet."})]));
    data.searches.forEach(function (s) { body.append(VPR.searchRow(s)); });
  }).catch(function (error) { document.getElementById("recent-error").textContent = error.message; });
})();

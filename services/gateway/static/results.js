/* Results per query: the query image, a table of predictions, a map with numbered markers, the search circle
   and (for demo queries) the true position; downloads as JSON and CSV. */
(function () {
  "use strict";
  const el = VPR.el;
  function haversine(lat1, lng1, lat2, lng2) {
    const r = 6371008.8, rad = Math.PI / 180;
    const a = Math.sin((lat2 - lat1) * rad / 2) ** 2 +
              Math.cos(lat1 * rad) * Math.cos(lat2 * rad) * Math.sin((lng2 - lng1) * rad / 2) ** 2;
    return 2 * r * Math.asin(Math.sqrt(a));
  }
  function metres(m) { return m < 1000 ? Math.round(m) + " m" : (m / 1000).toFixed(2) + " km"; }
  function absolute(url) { return url && !/^(\/|blob:|data:)/.test(url) ? "/" + url : url; }

  function trueposition(name) {
    if (!name) return Promise.resolve(null);
    return VPR.api("/api/v1/demo/queries?name=" + encodeURIComponent(name)).catch(function () { return null; });
  }

  function download(name, type, text) {
    const link = el("a", {href: URL.createObjectURL(new Blob([text], {type: type})), download: name});
    document.body.append(link); link.click(); link.remove();
  }
  const CSV_COLUMNS = ["query", "query_name", "rank", "city", "lat", "lng", "distance_m", "confidence", "knn_d",
                       "date", "nearest_stop", "pano_id", "cropped_index", "item_key", "no_match"];
  function csvCell(value) {
    const text = value === null || value === undefined ? "" : String(value);
    return /[",\n]/.test(text) ? '"' + text.replace(/"/g, '""') + '"' : text;
  }
  function toCsv(entries, distances) {
    const lines = [CSV_COLUMNS.join(",")];
    entries.forEach(function (entry, qi) {
      entry.predictions.forEach(function (p, pi) {
        const d = distances[qi] ? distances[qi][pi] : null;
        lines.push([entry.query.id, entry.query.name, p.rank, p.city, p.lat, p.lng,
                    d === null ? "" : Math.round(d), p.confidence, p.knn_d, p.date,
                    stop(p), p.pano_id, p.cropped_index, p.item_key, entry.no_match].map(csvCell).join(","));
      });
    });
    return lines.join("\n") + "\n";
  }
  function stop(p) { return p.metro || (p.poi && p.poi.name) || ""; }

  async function render(container, entries, context) {
    context = context || {};
    const circle = context.circle || null;
    container.replaceChildren();
    const truths = await Promise.all(entries.map(function (e) { return trueposition(e.query.name); }));
    const distances = entries.map(function (entry, qi) {
      const origin = truths[qi] || circle;
      return entry.predictions.map(function (p) { return origin ? haversine(origin.lat, origin.lng, p.lat, p.lng) : null; });
    });
    const downloads = el("div", {class: "downloads"}, [
      el("button", {type: "button", class: "secondary", id: "download-json", text: "Download JSON", onclick: function () {
        download("vpr-results.json", "application/json",
                 JSON.stringify({results: entries, parameters: context.parameters || null, true_positions: truths}, null, 2));
      }}),
      el("button", {type: "button", class: "secondary", id: "download-csv", text: "Download CSV", onclick: function () {
        download("vpr-results.csv", "text/csv", toCsv(entries, distances));
      }})]);
    container.append(downloads);
    entries.forEach(function (entry, qi) {
      const truth = truths[qi];
      const origin = truth ? "true position" : (circle ? "search centre" : null);
      const name = entry.query.name || ("image " + (qi + 1));
      const headingId = "query-" + qi + "-title";
      const imageUrl = (context.queryUrls || {})[qi] || absolute(entry.query.url);
      const figure = imageUrl ? el("figure", {class: "query-image"}, [
        el("img", {src: imageUrl, alt: "Query image " + name}),
        el("figcaption", {text: truth ? "True position: " + truth.lat.toFixed(5) + ", " + truth.lng.toFixed(5) + " (" + truth.city + ")"
                                       : "Not a demo query: true position unknown"})])
        : el("p", {class: "hint", text: "The query image was not saved (number to save was 0)."});
      // re-ranked searches also show how many local matches each candidate's geometry verified; a city whose
      // gallery features were still being prepared answers in global order, and says so
      const reranked = entry.predictions.some(function (p) { return p.verified !== null && p.verified !== undefined; });
      const unverified = entry.verification ? entry.verification.unverified : 0;
      const rows = entry.predictions.map(function (p, pi) {
        const d = distances[qi][pi];
        return el("tr", {}, [
          el("td", {text: p.rank}),
          el("td", {}, [el("img", {class: "thumb", loading: "lazy", width: 64, height: 48,
            alt: "Gallery crop " + p.rank + " in " + p.city,
            src: "/api/v1/gallery/" + encodeURIComponent(p.city) + "/items/thumbnail?size=128&key=" + encodeURIComponent(p.item_key)})]),
          el("td", {text: p.city}),
          el("td", {text: p.lat.toFixed(5) + ", " + p.lng.toFixed(5)}),
          el("td", {text: d === null ? "—" : metres(d)}),
          el("td", {text: p.confidence + "%"}),
          el("td", {text: p.date || "—"}),
          el("td", {text: stop(p) || "—"}),
          reranked ? el("td", {text: p.verified ? p.inliers : "not verified"}) : ""]);
      });
      if (!rows.length) rows.push(el("tr", {}, [el("td", {colspan: 8, text: "No prediction inside the area."})]));
      const table = el("div", {class: "table-wrap", tabindex: 0, role: "region", "aria-label": "Predictions table for " + name}, [el("table", {class: "predictions"}, [
        el("caption", {text: "Predictions for " + name}),
        el("thead", {}, [el("tr", {}, ["#", "Image", "City", "Lat, lng", "Distance" + (origin ? " to " + origin : ""),
                                       "Confidence", "Date", "Nearest stop"].concat(reranked ? ["Verified inliers"] : []).map(function (h) {
          return el("th", {scope: "col", text: h}); }))]),
        el("tbody", {}, rows)])]);
      const mapNode = el("div", {class: "map result-map", id: "result-map-" + qi, role: "region",
                                 "aria-label": "Map of the predictions for " + name});
      const failed = (entry.coverage && entry.coverage.failed || []);
      const section = el("section", {class: "card query-result", "aria-labelledby": headingId}, [
        el("h3", {id: headingId, text: "Query " + (qi + 1) + ": " + name}),
        failed.length ? el("p", {class: "error", text: "Not answered: " + failed.map(function (f) {
          return f.city + " (" + f.reason + ")"; }).join(", ")}) : "",
        // a calibrated model flags a query whose best candidate is too far to be its place (null: uncalibrated)
        entry.no_match ? el("p", {class: "no-match", role: "status", text: "No match: no gallery image is close " +
          "enough to this photo to be its place. The nearest candidates are listed anyway, with low confidence."}) : "",
        // ranking=voting: the order is the views' votes, not the distance column's
        entry.views ? el("p", {class: "hint voted", text: "Ranked by votes: each of this image's " + entry.views +
          " views voted for the places among its matches; places are in vote order, each shown by its best match."}) : "",
        unverified ? el("p", {class: "hint unverified", text: unverified + " of " + entry.predictions.length +
          " predictions are not re-ranked: the gallery's local features are still being prepared, so they " +
          "keep the global order"}) : "",
        el("div", {class: "result-grid"}, [figure, mapNode]),
        // the circle in words too: the map is a canvas, and not everyone sees it
        circle ? el("p", {class: "search-area", text: "Search area: within " + (circle.radius >= 1000 ?
          (circle.radius / 1000).toFixed(2) + " km" : Math.round(circle.radius) + " m") + " of " +
          circle.lat.toFixed(5) + ", " + circle.lng.toFixed(5)}) : "", table]);
      container.append(section);
      const view = VPRMap.create(mapNode, {noFit: true});
      const bounds = [];
      if (circle) {
        L.circle([circle.lat, circle.lng], {radius: circle.radius, color: "#1769aa", weight: 2, fillOpacity: 0.08,
                                            interactive: false}).addTo(view.map);
        if (!entry.predictions.length) bounds.push(L.latLng(circle.lat, circle.lng).toBounds(circle.radius * 2));
      }
      entry.predictions.forEach(function (p) {
        L.marker([p.lat, p.lng], {icon: VPRMap.numberIcon(p.rank), title: "Prediction " + p.rank + ": " + p.city,
                                  alt: "Prediction " + p.rank}).addTo(view.map);
        bounds.push(L.latLngBounds([p.lat, p.lng], [p.lat, p.lng]));
      });
      if (truth) {
        L.marker([truth.lat, truth.lng], {icon: VPRMap.numberIcon("★", "truth"), title: "True position",
                                          alt: "True position"}).addTo(view.map);
        bounds.push(L.latLngBounds([truth.lat, truth.lng], [truth.lat, truth.lng]));
      }
      if (bounds.length) {  // the markers (the circle is drawn, but may be far larger than they)
        const all = bounds.reduce(function (a, b) { return a.extend(b); }, L.latLngBounds(bounds[0].getSouthWest(), bounds[0].getNorthEast()));
        view.map.fitBounds(all.pad(0.2), {maxZoom: 18});
      }
    });
  }
  window.VPRResults = {render: render, toCsv: toCsv};
})();

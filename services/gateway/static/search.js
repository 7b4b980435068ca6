/* The search page: images (drag and drop or chooser), parameters, the area on the map, an async job with
   per-image progress, then the results. */
(function () {
  "use strict";
  const el = VPR.el, config = VPR.config;
  const form = document.getElementById("search-form");
  const input = document.getElementById("files");
  const dropzone = document.getElementById("dropzone");
  const list = document.getElementById("selected");
  const selected = [];  // {file, url}
  form.num_preds_per_query.max = config.maxK;
  form.num_preds_per_query.value = config.defaultK;
  form.num_preds_to_save.max = config.maxSave;

  function renderSelection() {
    list.replaceChildren();
    selected.forEach(function (item, index) {
      list.append(el("li", {class: "thumb-item"}, [
        el("img", {src: item.url, alt: item.file.name}),
        el("span", {class: "name", text: item.file.name}),
        el("button", {type: "button", class: "remove", "aria-label": "Remove " + item.file.name, text: "×",
                      onclick: function () {
                        URL.revokeObjectURL(item.url); selected.splice(index, 1); renderSelection();
                        (list.querySelector("button.remove") || input).focus();
                      }})]));
    });
  }
  function add(files) {
    const error = document.getElementById("files-error");
    error.textContent = "";
    Array.from(files).forEach(function (file) {
      if (!file.type.startsWith("image/")) { error.textContent = file.name + " is not an image."; return; }
      if (selected.length >= config.maxFiles) { error.textContent = "At most " + config.maxFiles + " images per search."; return; }
      selected.push({file: file, url: URL.createObjectURL(file)});
    });
    renderSelection();
  }
  input.addEventListener("change", function () { add(input.files); input.value = ""; });
  ["dragenter", "dragover"].forEach(function (name) {
    dropzone.addEventListener(name, function (e) { e.preventDefault(); dropzone.classList.add("over"); });
  });
  ["dragleave", "drop"].forEach(function (name) {
    dropzone.addEventListener(name, function (e) { e.preventDefault(); dropzone.classList.remove("over"); });
  });
  dropzone.addEventListener("drop", function (e) { if (e.dataTransfer) add(e.dataTransfer.files); });

  /* The area: centre marker (draggable), circle, edge handle (draggable), slider and coordinate fields. */
  const view = VPRMap.create(document.getElementById("search-map"));
  const map = view.map;
  const radius = form.radius, lat = form.center_lat, lng = form.center_lng;
  const radiusOut = document.getElementById("radius-out");
  let centre = null, circle = null, handle = null;
  function edgePoint() {
    const c = centre.getLatLng(), r = Number(radius.value) || 0;
    return L.latLng(c.lat, c.lng + r / (111320 * Math.cos(c.lat * Math.PI / 180)));
  }
  function drawArea() {
    const r = Number(radius.value);
    radiusOut.textContent = r > 0 ? (r >= 1000 ? (r / 1000).toFixed(2) + " km" : r + " m") : "off";
    radius.setAttribute("aria-valuetext", radiusOut.textContent);
    if (!centre) return;
    if (r > 0) {
      if (!circle) {
        circle = L.circle(centre.getLatLng(), {radius: r, color: "#1769aa", weight: 2, fillOpacity: 0.1}).addTo(map);
        handle = L.marker(edgePoint(), {draggable: true, title: "Drag to set the radius", alt: "Radius handle",
                                        icon: L.divIcon({className: "radius-handle", iconSize: [16, 16]})}).addTo(map);
        handle.on("drag", function () {
          const m = Math.round(map.distance(centre.getLatLng(), handle.getLatLng()) / 50) * 50;
          radius.value = Math.max(50, Math.min(Number(radius.max), m));
          circle.setRadius(Number(radius.value));
          radiusOut.textContent = radius.value + " m";
        });
        handle.on("dragend", drawArea);
      }
      circle.setLatLng(centre.getLatLng()); circle.setRadius(r); handle.setLatLng(edgePoint());
    } else if (circle) { circle.remove(); handle.remove(); circle = handle = null; }
  }
  function setCentre(latlng, pan) {
    lat.value = latlng.lat.toFixed(6); lng.value = latlng.lng.toFixed(6);
    if (!centre) {
      centre = L.marker(latlng, {draggable: true, title: "Search centre (drag to move)", alt: "Search centre"}).addTo(map);
      centre.on("drag", function () {
        const p = centre.getLatLng(); lat.value = p.lat.toFixed(6); lng.value = p.lng.toFixed(6); drawArea();
      });
    } else centre.setLatLng(latlng);
    if (Number(radius.value) === 0) radius.value = 500;
    drawArea();
    if (pan) map.setView(latlng, Math.max(map.getZoom(), 14));
  }
  map.on("click", function (e) { setCentre(e.latlng, false); });
  radius.addEventListener("input", drawArea);
  [lat, lng].forEach(function (field) {
    field.addEventListener("change", function () {
      const a = parseFloat(lat.value), b = parseFloat(lng.value);
      if (isFinite(a) && isFinite(b) && Math.abs(a) <= 90 && Math.abs(b) <= 180) setCentre(L.latLng(a, b), true);
    });
  });
  document.getElementById("clear-area").addEventListener("click", function () {
    if (centre) centre.remove(); if (circle) { circle.remove(); handle.remove(); }
    centre = circle = handle = null; lat.value = lng.value = ""; radius.value = 0; drawArea();
  });
  drawArea();

  /* The place search: the gallery's own cities and POIs. */
  const places = {};
  view.ready.then(function (cities) {
    const datalist = document.getElementById("places");
    cities.forEach(function (c) {
      if (c.bbox) places[c.city] = {lat: (c.bbox.min_lat + c.bbox.max_lat) / 2, lng: (c.bbox.min_lng + c.bbox.max_lng) / 2};
      (c.pois || []).forEach(function (p) { places[p.name + " (" + c.city + ")"] = {lat: p.lat, lng: p.lng}; });
    });
    Object.keys(places).sort().forEach(function (name) { datalist.append(el("option", {value: name})); });
  }).catch(function (e) { document.getElementById("place-error").textContent = "Places unavailable: " + e.message; });
  const place = document.getElementById("place");
  function findPlace() {
    const text = place.value.trim().toLowerCase();
    const error = document.getElementById("place-error");
    error.textContent = "";
    if (!text) return;
    const name = Object.keys(places).find(function (n) { return n.toLowerCase() === text; }) ||
                 Object.keys(places).find(function (n) { return n.toLowerCase().includes(text); });
    if (!name) { error.textContent = "No city or place in the gallery matches “" + place.value + "”."; return; }
    place.value = name;
    setCentre(L.latLng(places[name].lat, places[name].lng), true);
  }
  place.addEventListener("change", findPlace);
  place.addEventListener("keydown", function (e) { if (e.key === "Enter") { e.preventDefault(); findPlace(); } });

  /* Submit: an async job, polled for per-image progress. */
  const progress = document.getElementById("progress");
  const progressList = document.getElementById("progress-list");
  const bar = document.getElementById("progress-bar");
  const submit = document.getElementById("submit");
  function showProgress(status, names) {
    bar.value = status.progress || 0;
    progressList.replaceChildren();
    names.forEach(function (name, i) {
      const state = i < status.done ? "done" : (i === status.done && status.status === "running" ? "searching…" :
                    (status.status === "failed" ? "not searched" : "waiting"));
      progressList.append(el("li", {class: "state-" + state.replace(/\W/g, ""), text: name + ": " + state}));
    });
  }
  const sleep = function (ms) { return new Promise(function (r) { setTimeout(r, ms); }); };
  form.addEventListener("submit", async function (event) {
    event.preventDefault();
    VPR.clearErrors(form);
    if (!selected.length) { VPR.showError(form, {field: "files", message: "Choose at least one image."}); input.focus(); return; }
    const data = new FormData();
    selected.forEach(function (item) { data.append("files", item.file, item.file.name); });
    ["num_preds_per_query", "precision", "num_preds_to_save"].forEach(function (n) { data.append(n, form[n].value); });
    data.append("rerank", form.rerank.checked ? "on" : "off");
    data.append("ranking", form.ranking.value);
    const circleNow = centre && Number(radius.value) > 0 ?
      {lat: parseFloat(lat.value), lng: parseFloat(lng.value), radius: Number(radius.value)} : null;
    if (circleNow) { data.append("center_lat", lat.value); data.append("center_lng", lng.value); data.append("radius", radius.value); }
    data.append("async", "true");
    const names = selected.map(function (s) { return s.file.name; });
    const urls = {}; selected.forEach(function (s, i) { urls[i] = s.url; });
    submit.disabled = true;
    try {
      const job = await VPR.api("/api/v1/search", {method: "POST", body: data});
      progress.hidden = false;
      let status = {status: job.status, done: 0, progress: 0};
      showProgress(status, names);
      progress.scrollIntoView({block: "nearest"});
      while (status.status === "queued" || status.status === "running") {
        await sleep(400);
        status = await VPR.api(job.poll);
        showProgress(status, names);
      }
      if (status.status !== "done") throw new VPR.ApiError(500, {error: {message: "The search failed: " + (status.error || status.status)}});
      const results = document.getElementById("results");
      results.hidden = false;
      const body = document.getElementById("results-body");
      await VPRResults.render(body, status.results, {circle: circleNow, queryUrls: urls,
                                                     parameters: {num_preds_per_query: form.num_preds_per_query.value, precision: form.precision.value,
                                                                  num_preds_to_save: form.num_preds_to_save.value, rerank: form.rerank.checked,
                                                                  ranking: form.ranking.value,
                                                                  circle: circleNow, files: names}});
      body.prepend(el("p", {}, [el("a", {href: "/results?job=" + encodeURIComponent(job.job_id), text: "Link to these results"})]));
      document.getElementById("results-title").setAttribute("tabindex", "-1");
      document.getElementById("results-title").focus();
    } catch (error) {
      VPR.showError(form, error);
    } finally {
      submit.disabled = false;
    }
  });
})();

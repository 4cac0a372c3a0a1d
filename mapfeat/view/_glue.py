"""The page's glue script (plain JavaScript, kept as a string so it ships with the package).

It decodes the page's series (base64 typed arrays, the encoding plotly itself uses),
fills the time panels' traces from them, draws both figures with ``Plotly.newPlot`` and
drives the time cursor: the slider and the play button move the car on the map, the
cursor line on the time panels, the read-out table and the camera frame. Clicking a fix
or a time panel moves the cursor there. ``window.mapfeatView`` exposes ``setCursor(ms)``
and the decoded series for scripted use.
"""

from __future__ import annotations

__all__ = ["GLUE_JS"]

GLUE_JS = r"""
(function () {
  "use strict";
  var T0 = performance.now();
  var P = JSON.parse(document.getElementById("mapfeat-data").textContent);
  var TYPES = {f4: Float32Array, f8: Float64Array, i4: Int32Array, i2: Int16Array,
               u1: Uint8Array};
  // {dtype, bdata} as plotly encodes arrays; "add": an offset (times as integer ms
  // after the drive's start); "nan": the integer that stands for NULL
  function decode(o) {
    if (!o || o.bdata === undefined) return o;
    var s = atob(o.bdata), b = new Uint8Array(s.length);
    for (var i = 0; i < s.length; i++) b[i] = s.charCodeAt(i);
    var a = new TYPES[o.dtype](b.buffer);
    if (o.add === undefined && o.nan === undefined) return a;
    var f = new Float64Array(a.length), add = o.add || 0;
    for (var j = 0; j < a.length; j++) f[j] = a[j] === o.nan ? NaN : a[j] + add;
    return f;
  }
  var S = {};
  Object.keys(P.series).forEach(function (k) { S[k] = decode(P.series[k]); });
  var gap = P.gap_ms;
  S.car_t = S[P.car_time];

  // the latest index i with T[i] <= t (-1 before the first)
  function atOrBefore(T, t) {
    var lo = 0, hi = T.length - 1, ans = -1;
    while (lo <= hi) {
      var mid = (lo + hi) >> 1;
      if (T[mid] <= t) { ans = mid; lo = mid + 1; } else { hi = mid - 1; }
    }
    return ans;
  }
  function nearest(T, t) {
    var i = atOrBefore(T, t);
    if (i < 0) return T.length ? 0 : -1;
    if (i + 1 < T.length && T[i + 1] - t < t - T[i]) return i + 1;
    return i;
  }
  function clock(ms) {
    return new Date(Math.round(ms)).toISOString().substring(11, 23);
  }
  function fmt(v, digits) {
    if (v === null || v === undefined || Number.isNaN(v)) return "NULL";
    return digits === 0 ? String(Math.round(v)) : v.toFixed(digits);
  }

  var mapDiv = document.getElementById("map"), timeDiv = document.getElementById("time");
  // Long series are drawn min/max-decimated (a bucket's extremes, in time order, and a
  // gap where the bucket has one): the same picture at screen resolution, a fraction of
  // the drawing time. The read-out always uses the full series.
  function decimate(X, Y, maxPts) {
    var n = Y.length, k = Math.ceil(n / (maxPts / 2));
    if (k <= 1) return [X, Y];
    var ox = [], oy = [];
    for (var b = 0; b < n; b += k) {
      var lo = -1, hi = -1, gapped = false, e = Math.min(n, b + k);
      for (var i = b; i < e; i++) {
        var v = Y[i];
        if (Number.isNaN(v)) { gapped = true; continue; }
        if (lo < 0 || v < Y[lo]) lo = i;
        if (hi < 0 || v > Y[hi]) hi = i;
      }
      if (lo >= 0) {
        var a = Math.min(lo, hi), c = Math.max(lo, hi);
        ox.push(X[a]); oy.push(Y[a]);
        if (c !== a) { ox.push(X[c]); oy.push(Y[c]); }
      }
      if (gapped) { ox.push(X[e - 1]); oy.push(NaN); }
    }
    return [Float64Array.from(ox), Float32Array.from(oy)];
  }
  P.time.data.forEach(function (tr) {
    if (tr.meta && tr.meta.ref) {
      var xy = decimate(S[tr.meta.ref[0]], S[tr.meta.ref[1]], P.max_points);
      tr.x = xy[0]; tr.y = xy[1];
    }
  });
  var cfg = {responsive: true, displaylogo: false};
  var T1 = performance.now();
  Plotly.newPlot(mapDiv, P.map.data, P.map.layout, cfg);
  var T2 = performance.now();
  Plotly.newPlot(timeDiv, P.time.data, P.time.layout, cfg);
  var T3 = performance.now();

  // The car and the cursor line are overlays placed in pixels from the axes' own
  // data-to-pixel maps: a Plotly.relayout per cursor move would redraw every trace.
  var carDot = document.getElementById("car"), line = document.getElementById("time-cursor");
  var car = null, view = {car: null, cursor: P.t_min};
  function place(el, gd, xa, ya, x, y) {
    var fl = gd._fullLayout, ax = fl[xa], ay = fl[ya];
    if (!ax || !ay) { el.style.display = "none"; return; }
    var px = ax._offset + ax.c2p(x), py = y === null ? null : ay._offset + ay.c2p(y);
    var s = fl._size, inside = px >= s.l && px <= s.l + s.w &&
      (py === null || (py >= s.t && py <= s.t + s.h));
    el.style.display = inside ? "block" : "none";
    el.style.left = px + "px";
    if (py === null) { el.style.top = s.t + "px"; el.style.height = s.h + "px"; }
    else el.style.top = py + "px";
  }
  function placeOverlays() {
    if (view.car) place(carDot, mapDiv, "xaxis", "yaxis", view.car.x, view.car.y);
    else carDot.style.display = "none";
    place(line, timeDiv, "xaxis", "yaxis", view.cursor, null);
  }
  ["plotly_afterplot", "plotly_relayout", "plotly_relayouting"].forEach(function (e) {
    mapDiv.on(e, placeOverlays); timeDiv.on(e, placeOverlays);
  });

  var slider = document.getElementById("cursor");
  var cells = Array.prototype.slice.call(document.querySelectorAll("[data-series]"));
  var frameImg = document.getElementById("frame"), frameCap = document.getElementById("frame-time");

  function setCursor(t) {
    t = Math.min(Math.max(t, P.t_min), P.t_max);
    slider.value = t;
    document.getElementById("cursor-time").textContent =
      clock(t) + " UTC (+" + ((t - P.t_min) / 1000).toFixed(1) + " s)";
    var g = atOrBefore(S.grid_t, t), okg = g >= 0 && t - S.grid_t[g] <= gap;
    var c = atOrBefore(S.can_t, t), okc = c >= 0 && t - S.can_t[c] <= gap;
    cells.forEach(function (td) {
      var ref = td.dataset.series, digits = +td.dataset.digits, v = NaN;
      if (ref === "f:other_roads_heading_deg") {
        var lst = okg ? P.other_roads[S.other_roads_idx[g]] : null;
        td.textContent = lst === null ? "NULL"
          : "[" + lst.map(function (a) { return a.toFixed(digits); }).join(", ") + "]";
        td.dataset.value = lst === null ? "" : JSON.stringify(lst);
        return;
      }
      if (ref.indexOf("can:") === 0) { if (okc) v = S[ref][c]; }
      else if (okg) v = S[ref][g];
      td.textContent = fmt(v, digits);
      td.dataset.value = Number.isNaN(v) ? "" : String(v);
    });
    var k = atOrBefore(S.car_t, t);
    if (k >= 0 && Number.isFinite(S.car_x[k])) car = {x: S.car_x[k], y: S.car_y[k]};
    view.car = car; view.cursor = t;
    placeOverlays();
    if (P.frames.length) {
      var f = nearest(P.frame_t, t);
      frameImg.src = "data:image/jpeg;base64," + P.frames[f];
      frameCap.textContent = "frame " + clock(P.frame_t[f]) + " UTC (" +
        (P.frame_t[f] >= t ? "+" : "") + ((P.frame_t[f] - t) / 1000).toFixed(1) + " s)";
    }
    document.body.dataset.cursor = String(t);
  }

  slider.min = P.t_min; slider.max = P.t_max; slider.step = P.step_ms;
  slider.addEventListener("input", function () { setCursor(+slider.value); });

  var timer = null, play = document.getElementById("play"), rate = document.getElementById("rate");
  function stop() { if (timer) { clearInterval(timer); timer = null; } play.textContent = "▶ play"; }
  play.addEventListener("click", function () {
    if (timer) { stop(); return; }
    if (+slider.value >= P.t_max) setCursor(P.t_min);
    play.textContent = "❚❚ pause";
    var last = performance.now();
    timer = setInterval(function () {
      var now = performance.now(), t = +slider.value + (now - last) * (+rate.value);
      last = now;
      setCursor(t);
      if (t >= P.t_max) stop();
    }, 100);
  });
  mapDiv.on("plotly_click", function (ev) {
    var pt = ev.points[0];
    if (pt && pt.customdata !== undefined && pt.data.name !== "matched route") {
      setCursor(S.fix_t[pt.customdata]);
    }
  });
  timeDiv.on("plotly_click", function (ev) {
    var pt = ev.points[0];
    if (pt && typeof pt.x === "number") setCursor(pt.x);
    else if (pt) setCursor(Date.parse(String(pt.x).replace(" ", "T") + "Z"));
  });
  setCursor(P.t_min);
  var T4 = performance.now();
  // milliseconds since navigation start: script start, data decoded, map, time panels, ready
  var timing = {script: T0, decoded: T1, map: T2, time: T3, ready: T4};
  view.setCursor = setCursor; view.series = S; view.page = P; view.timing = timing;
  window.mapfeatView = view;
  document.body.dataset.ready = "1";
})();
"""

// endosfm run page: a canvas 2D point renderer (software z-buffer), the camera paths and frustums,
// and the video timeline. Written for this page; no library. Data: the JSON block #run-data.
(function () {
  'use strict';
  var D = JSON.parse(document.getElementById('run-data').textContent);
  var body = document.body;
  var dpr = Math.max(1, Math.min(2, window.devicePixelRatio || 1));
  var segs = D.segments;
  var P = D.points;
  var n = P.rgb.length;
  var xyz = new Float32Array(P.xyz);
  var BG = [12, 13, 16];
  var BG_PACKED = pack(BG[0], BG[1], BG[2]);
  var DROPPED = {
    blurred: '#8c2f39', underexposed: '#33407a', overexposed: '#b9b27a',
    too_little_motion: '#6a5640'
  };
  var KEPT_UNREGISTERED = '#80858e';
  // The mapper's status per frame (frames.csv's `status`, when it has one).
  var DROPPED_BY_SELECTION = '#b07fe0';
  var STATUS_LABEL = {
    keyframe: 'keyframe', localised: 'localised (not a keyframe)',
    'dropped-by-selection': 'dropped by keyframe selection', unregistered: 'kept, not registered'
  };
  var refs = D.references || [];

  function pack(r, g, b) { return ((255 << 24) | (b << 16) | (g << 8) | r) >>> 0; }
  function hexRgb(h) {
    var v = parseInt(h.slice(1), 16);
    return [(v >> 16) & 255, (v >> 8) & 255, v & 255];
  }
  var segRgb = segs.map(function (s) { return hexRgb(s.color); });
  var colPoint, colSeg;
  function pointColours() {
    colPoint = new Uint32Array(n); colSeg = new Uint32Array(n);
    for (var i = 0; i < n; i++) {
      var c = P.rgb[i];
      colPoint[i] = pack((c >> 16) & 255, (c >> 8) & 255, c & 255);
      var sc = segRgb[P.seg[i]] || [200, 200, 200];
      colSeg[i] = pack(sc[0], sc[1], sc[2]);
    }
  }
  pointColours();
  var i;

  // Bounds of everything drawn: the initial view frames it.
  var lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  function grow(a, k) {
    for (var d = 0; d < 3; d++) {
      var v = a[k + d];
      if (v < lo[d]) lo[d] = v;
      if (v > hi[d]) hi[d] = v;
    }
  }
  for (i = 0; i < n; i++) grow(xyz, 3 * i);
  segs.forEach(function (s) { for (var k = 0; k < s.centers.length; k += 3) grow(s.centers, k); });
  if (!(lo[0] <= hi[0])) { lo = [-1, -1, -1]; hi = [1, 1, 1]; }
  var center0 = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2];
  var radius = Math.max(0.5, Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]) / 2);

  // Camera of a decoded frame: frame index -> [segment, camera].
  var camOfFrame = {};
  segs.forEach(function (s, k) {
    s.frames.forEach(function (f, j) { if (f >= 0) camOfFrame[f] = [k, j]; });
  });

  // ---- 3D view -------------------------------------------------------------------------------
  var canvas = document.getElementById('view');
  var ctx = canvas.getContext('2d');
  var pickBox = document.getElementById('pick');
  var st = {};
  function resetView() {
    st.yaw = -0.35; st.pitch = 0.3; st.dist = radius * 1.7;
    st.t = center0.slice();
  }
  resetView();
  var opt = { points: true, cams: true, refs: true, segColors: false, size: 2 };
  var img = null, buf = null, depth = null, sx = null, sy = null, sz = null;
  var picked = -1, highlight = null, firstDone = false;

  function rotation() {
    var cy = Math.cos(st.yaw), syw = Math.sin(st.yaw), cp = Math.cos(st.pitch), sp = Math.sin(st.pitch);
    // M = Rx(pitch) * Ry(yaw); rows: screen right, screen up, towards the viewer.
    return [cy, 0, syw,
      sp * syw, cp, -sp * cy,
      -cp * syw, sp, cp * cy];
  }

  function sizeCanvas() {
    var w = Math.max(200, Math.round(canvas.clientWidth * dpr));
    var h = Math.max(200, Math.round(canvas.clientHeight * dpr));
    if (canvas.width !== w || canvas.height !== h || !img) {
      canvas.width = w; canvas.height = h;
      img = ctx.createImageData(w, h);
      buf = new Uint32Array(img.data.buffer);
      depth = new Float32Array(w * h);
    }
  }

  function render() {
    sizeCanvas();
    var W = canvas.width, H = canvas.height;
    var m = rotation(), f = 0.9 * Math.min(W, H) * 1.4, near = 1e-3 * radius;
    var cx = W / 2, cy = H / 2, tx = st.t[0], ty = st.t[1], tz = st.t[2], dist = st.dist;
    function project(x, y, z, out) {
      x -= tx; y -= ty; z -= tz;
      var zv = dist - (m[6] * x + m[7] * y + m[8] * z);
      if (zv < near) return false;
      out[0] = cx + f * (m[0] * x + m[1] * y + m[2] * z) / zv;
      out[1] = cy - f * (m[3] * x + m[4] * y + m[5] * z) / zv;
      out[2] = zv;
      return true;
    }
    buf.fill(BG_PACKED);
    depth.fill(Infinity);
    if (!sx || sx.length !== n) { sx = new Float32Array(n); sy = new Float32Array(n); sz = new Float32Array(n); }
    var s = Math.max(1, Math.round(opt.size * dpr)), half = s >> 1;
    var cols = opt.segColors ? colSeg : colPoint;
    var q = [0, 0, 0];
    for (var i = 0; i < n; i++) {
      sx[i] = -1e9;
      if (!opt.points) continue;
      if (!project(xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2], q)) continue;
      var u = Math.round(q[0]) - half, v = Math.round(q[1]) - half, zv = q[2];
      if (u + s <= 0 || v + s <= 0 || u >= W || v >= H) continue;
      sx[i] = q[0]; sy[i] = q[1]; sz[i] = zv;
      var col = cols[i];
      for (var dy = 0; dy < s; dy++) {
        var yy = v + dy;
        if (yy < 0 || yy >= H) continue;
        var row = yy * W;
        for (var dx = 0; dx < s; dx++) {
          var xx = u + dx;
          if (xx < 0 || xx >= W) continue;
          var k = row + xx;
          if (zv < depth[k]) { depth[k] = zv; buf[k] = col; }
        }
      }
    }
    ctx.putImageData(img, 0, 0);

    if (opt.cams) {
      var a = [0, 0, 0], b = [0, 0, 0];
      segs.forEach(function (sg, kseg) {
        var nc = sg.centers.length / 3;
        ctx.strokeStyle = sg.color;
        ctx.lineWidth = 2 * dpr;
        ctx.beginPath();
        var open = false;
        for (var j = 0; j < nc; j++) {
          if (project(sg.centers[3 * j], sg.centers[3 * j + 1], sg.centers[3 * j + 2], a)) {
            if (open) ctx.lineTo(a[0], a[1]); else ctx.moveTo(a[0], a[1]);
            open = true;
          } else open = false;
        }
        ctx.stroke();
        // Frustums: about 30 per segment (every k-th camera, the last one too), plus the
        // highlighted one; more would hide the path.
        var stride = Math.max(1, Math.ceil(nc / 30));
        ctx.lineWidth = 1 * dpr;
        for (j = 0; j < nc; j++) {
          var hl = highlight && highlight[0] === kseg && highlight[1] === j;
          if (j % stride !== 0 && j !== nc - 1 && !hl) continue;
          drawFrustum(sg, j, a, b, project, hl ? '#ffffff' : sg.color, hl ? 3 * dpr : dpr);
        }
      });
    }
    var refDrawn = 0;
    if (opt.refs) {
      var ra = [0, 0, 0];
      ctx.setLineDash([6 * dpr, 4 * dpr]);
      ctx.lineWidth = 2 * dpr;
      refs.forEach(function (rf) {
        ctx.strokeStyle = rf.color;
        rf.paths.forEach(function (pth) {
          var q3 = pth.xyz, shown = 0, open = false;
          ctx.beginPath();
          for (var j = 0; j < q3.length; j += 3) {
            if (project(q3[j], q3[j + 1], q3[j + 2], ra)) {
              if (open) ctx.lineTo(ra[0], ra[1]); else ctx.moveTo(ra[0], ra[1]);
              open = true;
              if (ra[0] >= 0 && ra[1] >= 0 && ra[0] < W && ra[1] < H) shown++;
            } else open = false;
          }
          ctx.stroke();
          if (shown >= 2) refDrawn++;
        });
      });
      ctx.setLineDash([]);
    }
    if (picked >= 0 && sx[picked] > -1e8) {
      ctx.strokeStyle = '#ffffff';
      ctx.lineWidth = 2 * dpr;
      ctx.beginPath();
      ctx.arc(sx[picked], sy[picked], 7 * dpr, 0, 2 * Math.PI);
      ctx.stroke();
    }
    if (!firstDone) {
      firstDone = true;
      // Non-blank pixels of what the canvas shows (read back, not counted while drawing).
      var data = ctx.getImageData(0, 0, W, H).data, lit = 0;
      for (var p = 0; p < data.length; p += 4) {
        if (data[p] !== BG[0] || data[p + 1] !== BG[1] || data[p + 2] !== BG[2]) lit++;
      }
      body.dataset.canvasPixels = String(lit);
      body.dataset.pointsDrawn = String(n);
      body.dataset.referencePaths = String(refDrawn);
    }
  }

  function drawFrustum(sg, j, a, b, project, color, width) {
    var c = sg.centers, k = sg.corners, apex = [0, 0, 0], pts = [];
    if (!project(c[3 * j], c[3 * j + 1], c[3 * j + 2], apex)) return;
    for (var e = 0; e < 4; e++) {
      var o = 12 * j + 3 * e, p = [0, 0, 0];
      if (!project(k[o], k[o + 1], k[o + 2], p)) return;
      pts.push(p);
    }
    ctx.strokeStyle = color;
    ctx.lineWidth = width;
    ctx.beginPath();
    for (e = 0; e < 4; e++) { ctx.moveTo(apex[0], apex[1]); ctx.lineTo(pts[e][0], pts[e][1]); }
    ctx.moveTo(pts[3][0], pts[3][1]);
    for (e = 0; e < 4; e++) ctx.lineTo(pts[e][0], pts[e][1]);
    ctx.stroke();
  }

  var pending = false;
  function redraw() {
    if (pending) return;
    pending = true;
    requestAnimationFrame(function () { pending = false; render(); });
  }

  // Mouse: drag rotates, shift- or right-drag pans, wheel zooms, a click picks.
  var drag = null;
  canvas.addEventListener('contextmenu', function (e) { e.preventDefault(); });
  canvas.addEventListener('mousedown', function (e) {
    drag = { x: e.clientX, y: e.clientY, x0: e.clientX, y0: e.clientY, pan: e.shiftKey || e.button === 2 };
    canvas.style.cursor = 'grabbing';
    e.preventDefault();
  });
  window.addEventListener('mousemove', function (e) {
    if (!drag) return;
    var dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    drag.x = e.clientX; drag.y = e.clientY;
    if (drag.pan) {
      var m = rotation(), f = 0.9 * Math.min(canvas.width, canvas.height) * 1.4;
      var sc = st.dist / f * dpr;
      for (var d = 0; d < 3; d++) st.t[d] += (-dx * m[d] + dy * m[3 + d]) * sc;
    } else {
      st.yaw += dx * 0.008;
      st.pitch = Math.max(-1.55, Math.min(1.55, st.pitch + dy * 0.008));
    }
    redraw();
  });
  window.addEventListener('mouseup', function (e) {
    if (!drag) return;
    var click = Math.abs(e.clientX - drag.x0) + Math.abs(e.clientY - drag.y0) < 4;
    drag = null;
    canvas.style.cursor = 'grab';
    if (click) pick(e);
  });
  canvas.addEventListener('wheel', function (e) {
    e.preventDefault();
    st.dist *= Math.exp(Math.max(-200, Math.min(200, e.deltaY)) * 0.0015);
    st.dist = Math.max(radius * 0.02, Math.min(radius * 50, st.dist));
    redraw();
  }, { passive: false });

  function pick(e) {
    var r = canvas.getBoundingClientRect();
    pickAt((e.clientX - r.left) * dpr, (e.clientY - r.top) * dpr);
  }

  // Picks the front-most point within 8 CSS pixels of canvas pixel (mx, my).
  function pickAt(mx, my) {
    var best = -1, bestZ = Infinity, r2 = (8 * dpr) * (8 * dpr);
    for (var i = 0; i < n; i++) {
      if (sx[i] < -1e8) continue;
      var dx = sx[i] - mx, dy = sy[i] - my;
      if (dx * dx + dy * dy <= r2 && sz[i] < bestZ) { bestZ = sz[i]; best = i; }
    }
    picked = best;
    if (best < 0) { pickBox.style.display = 'none'; } else { showPoint(best); }
    redraw();
  }

  function showPoint(i) {
    var c = P.rgb[i];
    pickBox.textContent = 'segment ' + segs[P.seg[i]].label + ', point ' + P.id[i] +
      '\ntrack length ' + P.track[i] + ' observations' +
      '\nreprojection error ' + P.err[i].toFixed(3) + ' px' +
      '\ncolour rgb(' + ((c >> 16) & 255) + ', ' + ((c >> 8) & 255) + ', ' + (c & 255) + ')';
    pickBox.style.display = 'block';
  }

  function bindCheck(id, key) {
    var el = document.getElementById(id);
    el.addEventListener('change', function () { opt[key] = el.checked; redraw(); });
  }
  bindCheck('show-points', 'points');
  bindCheck('show-cams', 'cams');
  bindCheck('seg-colors', 'segColors');
  bindCheck('show-refs', 'refs');
  // The points beyond the display budget: parsed and added only when asked for.
  var allBtn = document.getElementById('all-points');
  if (!D.more_points) allBtn.disabled = true;
  allBtn.addEventListener('click', function () {
    var el = document.getElementById('run-data-more');
    if (!el || !D.more_points) return;
    var M = JSON.parse(el.textContent);
    ['xyz', 'rgb', 'seg', 'track', 'err', 'id'].forEach(function (k) { P[k] = P[k].concat(M[k]); });
    el.textContent = '';
    D.more_points = 0;
    n = P.rgb.length;
    xyz = new Float32Array(P.xyz);
    pointColours();
    sx = null;
    allBtn.disabled = true;
    allBtn.textContent = 'all ' + n + ' points shown';
    body.dataset.pointsDrawn = String(n);
    redraw();
  });
  var sizeEl = document.getElementById('point-size');
  sizeEl.addEventListener('input', function () { opt.size = +sizeEl.value; redraw(); });
  document.getElementById('reset-view').addEventListener('click', function () {
    resetView(); picked = -1; highlight = null; pickBox.style.display = 'none'; redraw();
  });

  var legend = document.getElementById('seg-legend');
  segs.forEach(function (s) {
    var el = document.createElement('span');
    var sw = document.createElement('span');
    sw.className = 'sw'; sw.style.background = s.color;
    el.appendChild(sw);
    el.appendChild(document.createTextNode('segment ' + s.label + ': ' + s.frames.length +
      ' cameras, ' + s.num_points + ' points'));
    legend.appendChild(el);
  });
  if (!segs.length) legend.textContent = 'No model in this run (RUN/sparse/ holds none).';

  // ---- timeline ------------------------------------------------------------------------------
  var T = D.timeline, nf = T.index.length;
  var tl = document.getElementById('timeline'), tctx = tl.getContext('2d');
  var tip = document.getElementById('tip');
  var lay = {};
  var TS = T.statuses || [];
  function status(i) { var c = T.status ? T.status[i] : -1; return c >= 0 ? TS[c] : null; }
  function lighter(hex) {
    var c = hexRgb(hex);
    return 'rgb(' + c.map(function (v) { return Math.round(v + (255 - v) * 0.45); }).join(',') + ')';
  }
  function frameColor(i) {
    var g = T.segment[i], st = status(i);
    if (g >= 0) return st === 'localised' ? lighter(segs[g].color) : segs[g].color;
    if (g === -1) return st === 'dropped-by-selection' ? DROPPED_BY_SELECTION : KEPT_UNREGISTERED;
    return DROPPED[T.reasons[T.reason[i]]] || '#6b2a2a';
  }
  function drawTimeline() {
    var wcss = Math.max(200, tl.parentNode.clientWidth);
    var cell = Math.max(3, Math.min(24, Math.floor(wcss / Math.max(1, nf))));
    var perRow = Math.max(1, Math.floor(wcss / cell));
    var rows = Math.max(1, Math.ceil(nf / perRow));
    var rowH = 18, gap = 4;
    lay = { cell: cell, perRow: perRow, rowH: rowH, gap: gap };
    tl.style.height = (rows * (rowH + gap)) + 'px';
    tl.width = Math.round(wcss * dpr);
    tl.height = Math.round(rows * (rowH + gap) * dpr);
    tctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    tctx.clearRect(0, 0, wcss, rows * (rowH + gap));
    var drawn = 0;
    for (var i = 0; i < nf; i++) {
      var r = Math.floor(i / perRow), c = i % perRow;
      var x = c * cell, y = r * (rowH + gap);
      var dropped = T.segment[i] === -2 || status(i) === 'dropped-by-selection';
      tctx.fillStyle = frameColor(i);
      // Dropped frames are drawn lower: the gaps in the procedure stand out.
      var h = dropped ? Math.round(rowH * 0.55) : rowH;
      tctx.fillRect(x, y + rowH - h, Math.max(1, cell - (cell > 4 ? 1 : 0)), h);
      if (highlight && camOfFrame[T.index[i]] &&
          camOfFrame[T.index[i]][0] === highlight[0] && camOfFrame[T.index[i]][1] === highlight[1]) {
        tctx.strokeStyle = '#ffffff';
        tctx.lineWidth = 1.5;
        tctx.strokeRect(x + 0.5, y + 0.5, Math.max(1, cell - 1), rowH - 1);
      }
      drawn++;
    }
    body.dataset.timelineEntries = String(drawn);
  }
  function frameAt(e) {
    var r = tl.getBoundingClientRect();
    var x = e.clientX - r.left, y = e.clientY - r.top;
    var row = Math.floor(y / (lay.rowH + lay.gap)), col = Math.floor(x / lay.cell);
    if (col < 0 || col >= lay.perRow || row < 0) return -1;
    var i = row * lay.perRow + col;
    return i < nf ? i : -1;
  }
  function fmt(v, d) { return v === null || v === undefined ? '–' : (+v).toFixed(d); }
  function describe(i) {
    var g = T.segment[i], idx = T.index[i];
    var s = 'frame ' + idx + ' at ' + fmt(T.t[i], 3) + ' s\n';
    var st = status(i);
    if (g >= 0) {
      var cj = camOfFrame[idx];
      s += (st === 'localised' ? 'localised' : st === 'keyframe' ? 'keyframe' : 'registered') +
        ' in segment ' + segs[g].label +
        (cj ? ' (camera ' + (cj[1] + 1) + ' of ' + segs[g].frames.length + ', ' + segs[g].names[cj[1]] + ')' : '');
    } else if (g === -1) {
      s += st ? (STATUS_LABEL[st] || st) : 'kept, not registered';
    } else {
      s += 'dropped: ' + T.reasons[T.reason[i]].replace(/_/g, ' ');
    }
    s += '\nsharpness ' + fmt(T.sharpness[i], 1) + ' (threshold ' + fmt(T.threshold[i], 1) + ')' +
      '\nmean ' + fmt(T.mean[i], 1) + ', saturated ' + fmt(100 * T.saturated[i], 2) + ' %' +
      ', motion ' + fmt(T.motion[i], 2);
    if (T.inliers && (T.inliers[i] !== null || T.reproj[i] !== null)) {
      s += '\ninliers ' + fmt(T.inliers[i], 0) + ', reprojection error ' + fmt(T.reproj[i], 3) + ' px';
    }
    return s;
  }
  // Thumbnails: the nearest embedded one to the hovered frame (by decoded frame index).
  var TH = D.thumbs || { frame: [], jpeg: [] };
  var tipText = document.createElement('div'), tipImg = document.createElement('img');
  tipImg.id = 'tip-thumb';
  tipImg.addEventListener('load', function () {
    body.dataset.thumbLoaded = tipImg.naturalWidth + 'x' + tipImg.naturalHeight;
  });
  tip.appendChild(tipText); tip.appendChild(tipImg);
  function nearestThumb(f) {
    var a = TH.frame, lo2 = 0, hi2 = a.length - 1;
    if (hi2 < 0) return -1;
    while (lo2 < hi2) {
      var mid = (lo2 + hi2) >> 1;
      if (a[mid] < f) lo2 = mid + 1; else hi2 = mid;
    }
    if (lo2 > 0 && Math.abs(a[lo2 - 1] - f) <= Math.abs(a[lo2] - f)) lo2--;
    return lo2;
  }
  function showTip(i) {
    tipText.textContent = describe(i);
    var k = nearestThumb(T.index[i]);
    if (k >= 0) {
      var src = 'data:image/jpeg;base64,' + TH.jpeg[k];
      if (tipImg.getAttribute('src') !== src) tipImg.setAttribute('src', src);
      tipImg.dataset.frame = String(TH.frame[k]);
      tipImg.title = 'frame ' + TH.frame[k];
      tipImg.style.display = 'block';
    } else {
      tipImg.style.display = 'none';
    }
    tip.style.display = 'block';
    return k;
  }
  tl.addEventListener('mousemove', function (e) {
    var i = frameAt(e);
    if (i < 0) { tip.style.display = 'none'; return; }
    showTip(i);
    var wrap = tl.parentNode.getBoundingClientRect();
    var left = e.clientX - wrap.left + 14;
    if (left + tip.offsetWidth > wrap.width) left = Math.max(0, e.clientX - wrap.left - tip.offsetWidth - 14);
    tip.style.left = left + 'px';
    tip.style.top = (e.clientY - wrap.top + 14) + 'px';
  });
  tl.addEventListener('mouseleave', function () { tip.style.display = 'none'; });
  tl.addEventListener('click', function (e) {
    var i = frameAt(e);
    if (i < 0) return;
    var cj = camOfFrame[T.index[i]];
    highlight = cj || null;
    drawTimeline();
    redraw();
  });

  var tlegend = document.getElementById('timeline-legend');
  function legendItem(color, text) {
    var el = document.createElement('span'), sw = document.createElement('span');
    sw.className = 'sw'; sw.style.background = color;
    el.appendChild(sw); el.appendChild(document.createTextNode(text));
    tlegend.appendChild(el);
  }
  var counts = {};
  for (i = 0; i < nf; i++) {
    var key = T.segment[i] >= 0 ? 's' + T.segment[i] : (T.segment[i] === -1 ? 'k' : 'd' + T.reason[i]);
    counts[key] = (counts[key] || 0) + 1;
  }
  segs.forEach(function (s, k) {
    legendItem(s.color, 'segment ' + s.label + ' (' + (counts['s' + k] || 0) + ')');
  });
  legendItem(KEPT_UNREGISTERED, 'kept, not registered (' + (counts.k || 0) + ')');
  if (TS.length) {
    var nsel = 0, nloc = 0;
    for (i = 0; i < nf; i++) {
      if (status(i) === 'dropped-by-selection') nsel++;
      if (status(i) === 'localised' && T.segment[i] >= 0) nloc++;
    }
    if (segs.length) legendItem(lighter(segs[0].color), 'lighter: localised, not a keyframe (' + nloc + ')');
    legendItem(DROPPED_BY_SELECTION, 'dropped by keyframe selection (' + nsel + ')');
  }
  T.reasons.forEach(function (r, code) {
    if (r === 'kept' || !counts['d' + code]) return;
    legendItem(DROPPED[r] || '#6b2a2a', 'dropped: ' + r.replace(/_/g, ' ') + ' (' + counts['d' + code] + ')');
  });

  window.addEventListener('resize', function () { drawTimeline(); redraw(); });

  var t0 = performance.now();
  render();
  body.dataset.renderMs = String(Math.round(performance.now() - t0));
  drawTimeline();
  body.dataset.thumbnails = String(TH.frame.length);
  // #selftest (tests/view_page.rs): pick the first point on screen as a click there would, and
  // hover the middle frame of the timeline as the mouse would.
  if (location.hash === '#selftest' && nf > 0) {
    var mi = Math.floor(nf / 2), rr = tl.getBoundingClientRect();
    var cx0 = rr.left + (mi % lay.perRow) * lay.cell + lay.cell / 2;
    var cy0 = rr.top + Math.floor(mi / lay.perRow) * (lay.rowH + lay.gap) + lay.rowH / 2;
    tl.dispatchEvent(new MouseEvent('mousemove', { clientX: cx0, clientY: cy0, bubbles: true }));
    body.dataset.hoverFrame = String(T.index[mi]);
    body.dataset.hoverTip = tip.style.display === 'block' ? tipText.textContent.split('\n')[0] : '';
    body.dataset.hoverThumb = tipImg.style.display === 'block' ? (tipImg.dataset.frame || '') : '';
  }
  if (location.hash === '#selftest') {
    for (i = 0; i < n && sx[i] < -1e8; i++) { /* first visible point */ }
    if (i < n) {
      pickAt(sx[i], sy[i]);
      render();
      if (picked >= 0) {
        body.dataset.pickedTrack = String(P.track[picked]);
        body.dataset.pickedText = pickBox.textContent.replace(/\n/g, '; ');
      }
    }
  }
  body.dataset.readyMs = String(Math.round(performance.now()));
  // #bench (crates/bench/src/bin/view_page.rs): a redraw after a rotation, then "all points".
  if (location.hash === '#bench') {
    var tb = performance.now();
    for (var rep = 0; rep < 5; rep++) { st.yaw += 0.1; render(); }
    body.dataset.redrawMs = String(Math.round((performance.now() - tb) / 5));
    tb = performance.now();
    allBtn.click();
    render();
    body.dataset.allPointsMs = String(Math.round(performance.now() - tb));
  }
  body.dataset.ready = '1';
})();

/* The therapist's screen: its two plots, drawn with the vendored uPlot (window.uPlot).
 *
 *   RehabPlots.LivePlot   the running trial: hand force and assist force against the model's
 *                         band, fed sample by sample, in fixed memory
 *   RehabPlots.reportPlot a finished trial's recorded samples against the same band
 *
 * A band is {version, axis, t, lo, mid, hi}: E ± 2σ and E of the model's force over its own time
 * grid (Float64Arrays), drawn beneath the traces over the whole trial, so the therapist sees
 * where the force should go next, not only where it was.
 */
(function () {
  "use strict";

  const COLORS = { force: "#0b57d0", band: "rgba(10,125,50,0.18)", bandLine: "#0a7d32",
                   assist: "#c2410c" };
  const FONT = "16px system-ui", LABEL_FONT = "bold 16px system-ui";

  /** Fixed-capacity columns: time (s), hand force (N), assist force (N). When full, the oldest
   * quarter is dropped in one move: memory never grows, whatever the session's length. */
  class LiveBuffer {
    constructor(capacity) {
      this.capacity = capacity;
      this.cols = Array.from({ length: 3 }, () => new Float64Array(capacity));
      this.n = 0;
    }
    clear() { this.n = 0; }
    push(x, force, assist) {
      if (this.n === this.capacity) {
        const drop = this.capacity >> 2;
        for (const c of this.cols) c.copyWithin(0, drop);
        this.n -= drop;
      }
      this.cols[0][this.n] = x; this.cols[1][this.n] = force; this.cols[2][this.n] = assist;
      this.n += 1;
    }
    first() { return this.n ? this.cols[0][0] : 0; }
    last() { return this.n ? this.cols[0][this.n - 1] : 0; }
    /** How many samples have time <= ``x`` (times rise within a trial). */
    countUpTo(x) {
      let lo = 0, hi = this.n;
      while (lo < hi) { const mid = (lo + hi) >> 1; if (this.cols[0][mid] <= x) lo = mid + 1; else hi = mid; }
      return lo;
    }
    views(n = this.n) { return this.cols.map((c) => c.subarray(0, n)); }
  }

  /** Draw ``band`` (filled E ± 2σ, E dashed) inside the plot area, before the series. */
  function drawBand(u, band) {
    if (!band) return;
    const ctx = u.ctx, n = band.t.length, dpr = devicePixelRatio;
    const px = (t) => u.valToPos(t, "x", true), py = (v) => u.valToPos(v, "y", true);
    ctx.save();
    ctx.beginPath();
    ctx.rect(u.bbox.left, u.bbox.top, u.bbox.width, u.bbox.height);
    ctx.clip();
    ctx.beginPath();
    for (let i = 0; i < n; i++) ctx.lineTo(px(band.t[i]), py(band.hi[i]));
    for (let i = n - 1; i >= 0; i--) ctx.lineTo(px(band.t[i]), py(band.lo[i]));
    ctx.closePath();
    ctx.fillStyle = COLORS.band;
    ctx.fill();
    ctx.lineWidth = 1.5 * dpr;
    ctx.strokeStyle = COLORS.bandLine;
    ctx.setLineDash([8 * dpr, 6 * dpr]);
    ctx.beginPath();
    for (let i = 0; i < n; i++) ctx.lineTo(px(band.t[i]), py(band.mid[i]));
    ctx.stroke();
    ctx.restore();
  }

  /** [lo, hi] of ``band`` and ``columns`` (N), rounded out to whole newtons. */
  function extent(band, columns) {
    let lo = -1, hi = 1;
    const take = (v) => { if (isFinite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); } };
    if (band) { band.lo.forEach(take); band.hi.forEach(take); }
    for (const c of columns) c.forEach(take);
    return [Math.floor(lo - 0.5), Math.ceil(hi + 0.5)];
  }

  function options(width, height, getBand, xRange, yRange) {
    return {
      width, height, legend: { show: false }, cursor: { show: false },
      scales: { x: { time: false, range: xRange }, y: { range: yRange } },
      axes: [{ label: "time in trial (s)", size: 50, font: FONT, labelFont: LABEL_FONT },
             { label: "force (N)", size: 60, font: FONT, labelFont: LABEL_FONT }],
      series: [{}, { label: "hand force", stroke: COLORS.force, width: 3 },
               { label: "assist force", stroke: COLORS.assist, width: 3 }],
      hooks: { drawAxes: [(u) => drawBand(u, getBand())] },
    };
  }

  const widthOf = (el) => Math.max(320, el.clientWidth - 8);

  /** The running trial's plot. Each animation frame reveals the samples up to a play-out time
   * that follows the newest sample ``playoutS`` behind, at the wall clock's pace (±25 % to
   * hold that lag, never more than ``maxLagS`` behind): samples arrive in bursts over a loaded
   * network, and drawing each burst at once would make the trace jump; revealed at the clock's
   * pace it moves on every frame (the newest revealed point interpolated between samples). A
   * frame with nothing new to show draws nothing. */
  class LivePlot {
    constructor(el, { capacity, height, playoutS = 0.15, maxLagS = 0.5 }) {
      this.el = el; this.height = height; this.playoutS = playoutS; this.maxLagS = maxLagS;
      this.buf = new LiveBuffer(capacity);
      this.band = null; this.durationS = 16; this.yLo = -1; this.yHi = 1;
      this.showX = -Infinity; this.shown = 0; this.tip = null; this.dirty = false;
      this.lastFrame = null;
      this.shownCols = Array.from({ length: 3 }, () => new Float64Array(capacity + 1));
      this.frames = 0; this.draws = 0; this.drawMs = 0;
      const opts = options(widthOf(el), height, () => this.band,
        () => [this.buf.first(), Math.max(this.durationS, Math.min(this.showX, this.buf.last()))],
        () => [this.yLo, this.yHi]);
      opts.hooks.draw = [() => { this.draws += 1; }];
      this.u = new uPlot(opts, this.buf.views(), el);
      requestAnimationFrame((now) => this.frame(now));
    }

    /** A new trial of about ``durationS`` seconds: forget the last one's trace. */
    reset(durationS) {
      this.buf.clear();
      this.showX = -Infinity; this.shown = 0; this.yLo = -1; this.yHi = 1;
      this.durationS = durationS;
      this.dirty = true;
    }

    setBand(band) {
      this.band = band;
      if (band) {
        this.durationS = Math.max(this.durationS, band.t[band.t.length - 1]);
        const [lo, hi] = extent(band, []);
        this.widen(lo); this.widen(hi);
      }
      this.dirty = true;
    }

    push(x, force, assist) {
      this.widen(force); this.widen(assist);
      this.buf.push(x, force, assist);
    }

    /** Grow the force range to hold ``v``; it never shrinks within a trial: a steady scale is
     * what makes the trace readable from across the room. */
    widen(v) {
      if (!isFinite(v)) return;
      if (v < this.yLo + 0.5) this.yLo = Math.floor(v - 1);
      if (v > this.yHi - 0.5) this.yHi = Math.ceil(v + 1);
    }

    frame(now) {
      this.frames += 1;
      const buf = this.buf;
      if (buf.n) {
        const newest = buf.last();
        const dt = this.lastFrame === null ? 0 : Math.min((now - this.lastFrame) / 1000, 0.25);
        const pace = Math.min(1.25, Math.max(0.8, 1 + (newest - this.showX - this.playoutS)));
        this.showX = Math.min(newest, Math.max(this.showX + dt * pace, newest - this.maxLagS));
      }
      const shown = buf.countUpTo(this.showX);
      const tip = shown > 0 && shown < buf.n ? this.showX : null;  // inside sample gap
      if (shown !== this.shown || tip !== this.tip || this.dirty) {
        this.shown = shown;
        this.tip = tip;
        this.dirty = false;
        const t0 = performance.now();
        this.u.setData(this.display(shown, tip));
        this.drawMs += performance.now() - t0;
      }
      this.lastFrame = now;
      requestAnimationFrame((t) => this.frame(t));
    }

    /** The first ``shown`` samples and, at time ``tip`` (or none), the point between the last
     * of them and the next, interpolated: the trace grows on every frame, not per sample. The
     * display columns are allocated once, like the buffer's. */
    display(shown, tip) {
      const cols = this.buf.cols, out = this.shownCols;
      for (let j = 0; j < 3; j++) out[j].set(cols[j].subarray(0, shown));
      if (tip === null) return out.map((c) => c.subarray(0, shown));
      const x0 = cols[0][shown - 1], x1 = cols[0][shown];
      const f = x1 > x0 ? (tip - x0) / (x1 - x0) : 1;
      out[0][shown] = tip;
      for (let j = 1; j < 3; j++) out[j][shown] = cols[j][shown - 1] + f * (cols[j][shown] - cols[j][shown - 1]);
      return out.map((c) => c.subarray(0, shown + 1));
    }

    resize() { this.u.setSize({ width: widthOf(this.el), height: this.height }); }

    stats() {
      return { points: this.buf.n, capacity: this.buf.capacity, shown: this.shown,
               frames: this.frames, draws: this.draws, drawMs: this.drawMs,
               band: this.band ? this.band.version : null };
    }
  }

  /** A finished trial's plot from its recorded samples (TrialSamplesPublic) on ``axis``. */
  function reportPlot(el, height, samples, band, axis) {
    const x = Float64Array.from(samples.time_s, (v) => v ?? 0);
    const data = [x, Float64Array.from(samples.force_n, (f) => f[axis] ?? 0),
                  Float64Array.from(samples.assist_force_n, (f) => f[axis] ?? 0)];
    const end = Math.max(x.length ? x[x.length - 1] : 0, band ? band.t[band.t.length - 1] : 0);
    const [lo, hi] = extent(band, data.slice(1));
    const u = new uPlot(options(widthOf(el), height, () => band, () => [0, end || 1], () => [lo, hi]),
                        data, el);
    return { destroy: () => u.destroy(), resize: () => u.setSize({ width: widthOf(el), height }) };
  }

  window.RehabPlots = { LivePlot, LiveBuffer, reportPlot };
})();

/*
 * thrifty-study page bridge: teleop keys and chimes for one viser page.
 *
 * Loaded by the <img onerror> loader that app/bridge.py puts into each viser client's GUI
 * (web_assets/bridge_loader.html). The loader passes two data attributes on this <script>:
 *   data-token   the per-viser-client secret the Python side issued for this page
 *   data-origin  http(s)://host:port of the bridge server (serves this file and /ws)
 *   data-lock    "1": W/A/S/D never reach viser's camera on this page (also in "hello")
 *
 * What it does:
 *  - Capture-phase keydown/keyup listeners on window. While teleop is armed for this page,
 *    the teleop keys (w a s d r f c v space; the list comes from Python in "hello") and the
 *    physical W/A/S/D keys are stopped before viser's camera (document listeners) sees them.
 *    Digits 1..9 ("take over robot N") are always sent, and never stopped.
 *  - Keys typed into text fields, textareas, selects or contenteditable are ignored: typing
 *    never drives a robot.
 *  - Every teleop key down/up goes to Python as JSON over a websocket authenticated with the
 *    token: {t:"key", k, d (1 down / 0 up), r (auto-repeat), y (synthetic release), s (seq),
 *    ts (ms since epoch), rb (the robot this page shows, -1 none), v (the view number it
 *    confirmed)}. A window blur releases held keys (y=1): browsers drop the keyup.
 *  - Teleop views: Python says {t:"view", robot, v} when the teleop view switches robot. The
 *    page writes "Now: Robot N" into its own badge (#thrifty-now), waits two animation frames
 *    (the badge is on screen) and answers {t:"view_ack", v, rb}; only from then on do its keys
 *    carry the new robot. {t:"ready", v} (the server's lockout is over) sets
 *    body[data-thrifty-keys]="1"; {t:"dropped", served} flashes "Now: Robot N" when a key was
 *    not applied. A hidden tab draws no frames, so it never confirms a view.
 *  - hello.camera_locked: W/A/S/D never reach viser's camera, armed or not (the app moves it).
 *  - The page URL's ?token= (the study's access token, `serve --token`) goes along as
 *    &access=...; without it a server with a token refuses the socket.
 *  - The page URL's ?seat=K (operator seat K, 1-based) goes along as &seat=K (app.roles).
 *  - Chimes: Web Audio two-tone bell. Audio is locked until the page has had a user gesture;
 *    a "click to enable sound" button is shown until then. window.__thriftyChimes counts
 *    {requested, played, blocked, completed}.
 *
 * Depends on viser 1.1.1's page only in that viser's camera listens on `document` in the
 * bubble phase (CameraControls.tsx) and its hotkeys on the document element: a window
 * capture listener runs before both.
 */
(function () {
  "use strict";

  var script = document.currentScript;
  if (!script || !script.dataset || !script.dataset.token) return;
  var token = script.dataset.token;
  var origin = script.dataset.origin || "";
  // The study's access token (serve --token), from the page URL's ?token=...: the bridge
  // refuses pages without it when the server has one.
  var access = null;
  // The operator seat this tab asks for (?seat=2: the second operator; docs/ARCHITECTURE.md,
  // "Operator seats"), sent along as &seat=...; none: the server gives the next free seat.
  var seat = null;
  try {
    var query = new URLSearchParams(window.location.search);
    access = query.get("token");
    seat = query.get("seat");
  } catch (err) {
    access = null;
    seat = null;
  }

  var previous = window.__thriftyBridge;
  if (previous && previous.token === token && !previous.isClosed()) return; // loader re-ran
  if (previous && typeof previous.shutdown === "function") previous.shutdown(); // new viser client

  var DIGITS = { 1: 1, 2: 1, 3: 1, 4: 1, 5: 1, 6: 1, 7: 1, 8: 1, 9: 1 };
  var teleopKeys = { w: 1, a: 1, s: 1, d: 1, r: 1, f: 1, c: 1, v: 1, space: 1 };
  var CAMERA_CODES = { KeyW: 1, KeyA: 1, KeyS: 1, KeyD: 1 };
  var NON_TEXT_INPUTS = {
    checkbox: 1, radio: 1, button: 1, submit: 1, reset: 1, range: 1, color: 1, file: 1, image: 1,
  };

  var chimes = window.__thriftyChimes;
  if (!chimes || typeof chimes !== "object") {
    chimes = { requested: 0, played: 0, blocked: 0, completed: 0, lastError: null };
    window.__thriftyChimes = chimes;
  }

  var state = {
    token: token,
    clientId: null,
    connected: false,
    armed: false,
    closed: false,
    seq: 0,
    sent: 0,
    notSent: 0, // events while the socket was down (dropped, never queued: stale keys are harmful)
    ignoredTyping: 0,
    stopped: 0, // key events kept from viser's camera
    received: 0,
    audioUnlocked: false,
    audioState: "none",
    lastMessage: null,
    // from the loader (data-lock), so that it holds from the first key, before "hello" is read
    cameraLocked: script.dataset.lock === "1",
    view: 0, // the view number this page confirmed it shows
    shownRobot: null, // the robot of that view (null: none)
    keysReady: false, // the server's lockout for that view is over
    dropped: 0, // "dropped" notices received
    unarmedKeys: 0, // teleop keys pressed while this page was not armed (never sent)
  };
  var viewToken = 0; // the latest view message (older pending renders are abandoned)
  var nowEl = null;
  var noticeTimer = null;

  var ws = null;
  var retryMs = 250;
  var retryTimer = null;
  var held = {}; // teleop key name -> true while down (we sent the down)
  var stoppedCodes = {}; // event.code -> true when its keydown was stopped (stop the keyup too)
  var promptEl = null;
  var showPrompt = true;
  var audio = { ctx: null };

  // ------------------------------------------------------------------ helpers
  function now() {
    return performance.timeOrigin + performance.now();
  }

  function isTextEntry(el) {
    if (!el || el.nodeType !== 1) return false;
    var tag = el.tagName;
    if (tag === "TEXTAREA" || tag === "SELECT") return true;
    if (tag === "INPUT") return !NON_TEXT_INPUTS[String(el.type || "text").toLowerCase()];
    return !!el.isContentEditable;
  }

  function typingInto(event) {
    if (event.isComposing) return true;
    if (isTextEntry(event.target) || isTextEntry(document.activeElement)) return true;
    var path = typeof event.composedPath === "function" ? event.composedPath() : [];
    return path.length > 0 && isTextEntry(path[0]);
  }

  // Teleop key name ("w", "space", "1".."9") of an event, or null.
  function keyName(event, ignoreModifiers) {
    if (!ignoreModifiers && (event.ctrlKey || event.metaKey || event.altKey)) return null;
    var k = event.key;
    var code = event.code || "";
    if (k === " " || k === "Spacebar" || code === "Space") return "space";
    if (typeof k === "string" && k.length === 1) {
      var lower = k.toLowerCase();
      if (teleopKeys[lower]) return lower;
      if (DIGITS[lower]) return lower;
      if (/[a-z]/.test(lower)) return null; // a latin letter that is not a teleop key
    }
    // Non-latin layouts, or Shift+digit: fall back to the physical key.
    var m = /^Key([A-Z])$/.exec(code);
    if (m && teleopKeys[m[1].toLowerCase()]) return m[1].toLowerCase();
    m = /^(?:Digit|Numpad)([1-9])$/.exec(code);
    if (m) return m[1];
    return null;
  }

  function send(obj) {
    if (!ws || ws.readyState !== 1) {
      state.notSent += 1;
      return false;
    }
    state.seq += 1;
    obj.s = state.seq;
    obj.ts = now();
    try {
      ws.send(JSON.stringify(obj));
      state.sent += 1;
      return true;
    } catch (err) {
      state.notSent += 1;
      return false;
    }
  }

  function sendKey(name, down, repeat, synthetic) {
    return send({
      t: "key", k: name, d: down ? 1 : 0, r: repeat ? 1 : 0, y: synthetic ? 1 : 0,
      rb: state.shownRobot === null ? -1 : state.shownRobot, v: state.view,
    });
  }

  // ------------------------------------------------------------------ teleop view badge
  function ensureNow() {
    if (nowEl || !document.body) return nowEl;
    nowEl = document.createElement("div");
    nowEl.id = "thrifty-now";
    nowEl.setAttribute("data-testid", "thrifty-now");
    nowEl.setAttribute("role", "status");
    nowEl.setAttribute("aria-live", "assertive");
    var s = nowEl.style;
    s.position = "fixed";
    s.top = "12px";
    s.left = "50%";
    s.transform = "translateX(-50%)";
    s.zIndex = "10000";
    s.padding = "6px 16px";
    s.font = "700 18px system-ui, sans-serif";
    s.color = "#fff";
    s.borderRadius = "8px";
    s.boxShadow = "0 2px 10px rgba(0,0,0,0.25)";
    s.pointerEvents = "none";
    s.display = "none";
    document.body.appendChild(nowEl);
    return nowEl;
  }

  function paintNow() {
    var el = ensureNow();
    if (!el) return;
    var robot = state.shownRobot;
    el.dataset.robot = robot === null ? "" : String(robot);
    el.dataset.ready = state.keysReady ? "1" : "0";
    if (robot === null) {
      el.style.display = "none";
      return;
    }
    var flashing = noticeTimer !== null;
    el.textContent = (flashing ? "Key not sent. " : "") + "Now: Robot " + (robot + 1) +
      (flashing || state.keysReady ? "" : " (get ready)");
    el.style.background = flashing ? "#c92a2a" : state.keysReady ? "#2b8a3e" : "#495057";
    el.style.display = "block";
  }

  function onView(robot, v) {
    var token = ++viewToken;
    state.keysReady = false;
    if (document.body) document.body.dataset.thriftyKeys = "0";
    var el = ensureNow();
    if (el) {
      el.dataset.pending = String(v);
      // the new robot goes on screen first; the keys carry it once it has been drawn
      el.textContent = robot === null ? "" : "Now: Robot " + (robot + 1) + " (get ready)";
      el.style.background = "#495057";
      el.style.display = robot === null ? "none" : "block";
    }
    var raf = window.requestAnimationFrame || function (f) { return setTimeout(f, 16); };
    raf(function () {
      raf(function () {
        if (token !== viewToken || state.closed) return; // a newer view came meanwhile
        state.view = v;
        state.shownRobot = robot;
        if (el) delete el.dataset.pending;
        paintNow();
        send({ t: "view_ack", v: v, rb: robot === null ? -1 : robot });
      });
    });
  }

  function onReady(v) {
    if (v !== state.view || state.shownRobot === null) return; // keys count for a shown robot only
    state.keysReady = true;
    if (document.body) document.body.dataset.thriftyKeys = "1";
    paintNow();
  }

  function onDropped(served) {
    state.dropped += 1;
    if (noticeTimer !== null) clearTimeout(noticeTimer);
    noticeTimer = setTimeout(function () {
      noticeTimer = null;
      paintNow();
    }, 1500);
    var el = ensureNow();
    if (el) {
      el.dataset.dropped = String(state.dropped);
      var robot = typeof served === "number" ? served : null;
      el.textContent = robot === null ? "Key not sent: no robot under your control" : "Key not sent. Now: Robot " + (robot + 1);
      el.style.background = "#c92a2a";
      el.style.display = "block";
    }
  }

  function releaseHeld(onlyTeleop) {
    Object.keys(held).forEach(function (name) {
      if (onlyTeleop && DIGITS[name]) return;
      delete held[name];
      sendKey(name, false, false, true);
    });
  }

  // ------------------------------------------------------------------ keyboard
  function onKeyDown(event) {
    unlockAudio();
    if (state.closed) return;
    var typing = typingInto(event);
    var name = keyName(event, false);
    if (typing) {
      if (name) state.ignoredTyping += 1;
      return;
    }
    var teleop = name !== null && teleopKeys[name] === 1;
    var cameraKey = CAMERA_CODES[event.code] === 1 && !(event.ctrlKey || event.metaKey || event.altKey);
    if ((state.armed && (teleop || cameraKey)) || (state.cameraLocked && cameraKey)) {
      event.preventDefault();
      event.stopImmediatePropagation();
      stoppedCodes[event.code] = true;
      state.stopped += 1;
    }
    if (name === null) return;
    if (teleop && !state.armed && !DIGITS[name] && !event.repeat) state.unarmedKeys += 1;
    if (!DIGITS[name] && !(state.armed && teleop)) return; // disarmed: only digits are sent
    held[name] = true;
    sendKey(name, true, event.repeat, false);
  }

  function onKeyUp(event) {
    if (state.closed) return;
    if (stoppedCodes[event.code]) {
      delete stoppedCodes[event.code];
      event.preventDefault();
      event.stopImmediatePropagation();
      state.stopped += 1;
    }
    var name = keyName(event, true);
    if (name !== null && held[name]) {
      delete held[name];
      sendKey(name, false, false, false);
    }
  }

  function onBlur() {
    stoppedCodes = {};
    releaseHeld(false);
  }

  function onVisibility() {
    if (document.visibilityState === "hidden") onBlur();
  }

  // ------------------------------------------------------------------ audio
  function setAudioUnlocked() {
    var ctx = audio.ctx;
    state.audioState = ctx ? ctx.state : "none";
    if (ctx && ctx.state === "running" && !state.audioUnlocked) {
      state.audioUnlocked = true;
      hidePrompt();
      send({ t: "audio", unlocked: 1, state: ctx.state });
    }
  }

  function unlockAudio() {
    if (state.audioUnlocked && audio.ctx && audio.ctx.state === "running") return;
    try {
      if (!audio.ctx) {
        var Ctor = window.AudioContext || window.webkitAudioContext;
        if (!Ctor) {
          chimes.lastError = "no Web Audio";
          return;
        }
        audio.ctx = new Ctor();
      }
      if (audio.ctx.state === "suspended") {
        audio.ctx.resume().then(setAudioUnlocked, function (err) {
          chimes.lastError = String(err);
        });
      }
      setAudioUnlocked();
    } catch (err) {
      chimes.lastError = String(err);
    }
  }

  function tone(ctx, freq, start, duration, peak) {
    var osc = ctx.createOscillator();
    var overtone = ctx.createOscillator();
    var gain = ctx.createGain();
    var overGain = ctx.createGain();
    osc.type = "sine";
    overtone.type = "sine";
    osc.frequency.setValueAtTime(freq, start);
    overtone.frequency.setValueAtTime(freq * 2.76, start); // bell-like inharmonic partial
    gain.gain.setValueAtTime(0.0001, start);
    gain.gain.exponentialRampToValueAtTime(peak, start + 0.012);
    gain.gain.exponentialRampToValueAtTime(0.0001, start + duration);
    overGain.gain.setValueAtTime(0.0001, start);
    overGain.gain.exponentialRampToValueAtTime(peak * 0.25, start + 0.008);
    overGain.gain.exponentialRampToValueAtTime(0.0001, start + duration * 0.4);
    osc.connect(gain);
    overtone.connect(overGain);
    gain.connect(ctx.destination);
    overGain.connect(ctx.destination);
    osc.start(start);
    overtone.start(start);
    osc.stop(start + duration + 0.05);
    overtone.stop(start + duration + 0.05);
    return osc;
  }

  // Returns "played" or "blocked".
  function chime(volume) {
    chimes.requested += 1;
    var ctx = audio.ctx;
    if (!ctx || ctx.state !== "running") {
      chimes.blocked += 1;
      flashPrompt();
      return "blocked";
    }
    try {
      var v = typeof volume === "number" && volume > 0 && volume <= 1 ? volume : 0.35;
      var t = ctx.currentTime + 0.01;
      var startedAt = ctx.currentTime;
      tone(ctx, 880.0, t, 0.45, v);
      var last = tone(ctx, 1318.5, t + 0.16, 0.7, v * 0.8);
      last.onended = function () {
        // The audio clock moved while the chime played: it really went to the output.
        if (ctx.currentTime > startedAt) chimes.completed += 1;
      };
      chimes.played += 1;
      return "played";
    } catch (err) {
      chimes.lastError = String(err);
      chimes.blocked += 1;
      return "blocked";
    }
  }

  // ------------------------------------------------------------------ prompt
  function ensurePrompt() {
    if (promptEl || state.audioUnlocked || !showPrompt || !document.body) return;
    promptEl = document.createElement("button");
    promptEl.type = "button";
    promptEl.id = "thrifty-sound-prompt";
    // A bell drawn inline (no emoji font needed), then the label.
    promptEl.innerHTML =
      '<svg width="18" height="18" viewBox="0 0 24 24" aria-hidden="true" ' +
      'style="vertical-align:-3px;margin-right:8px"><path fill="currentColor" d="M12 22a2.5 ' +
      '2.5 0 0 0 2.45-2h-4.9A2.5 2.5 0 0 0 12 22zm7-6V11a7 7 0 0 0-5.5-6.84V3.5a1.5 1.5 0 0 ' +
      '0-3 0v.66A7 7 0 0 0 5 11v5l-2 2v1h18v-1z"/></svg>Click to enable sound alerts';
    promptEl.setAttribute("aria-label", "Click to enable sound alerts");
    var s = promptEl.style;
    s.position = "fixed";
    s.left = "16px";
    s.bottom = "64px";
    s.zIndex = "10000";
    s.padding = "10px 16px";
    s.font = "600 15px system-ui, sans-serif";
    s.color = "#fff";
    s.background = "#e8590c";
    s.border = "none";
    s.borderRadius = "8px";
    s.boxShadow = "0 2px 10px rgba(0,0,0,0.25)";
    s.cursor = "pointer";
    promptEl.addEventListener("click", function () {
      unlockAudio();
      if (promptEl) promptEl.blur();
    });
    document.body.appendChild(promptEl);
  }

  function hidePrompt() {
    if (promptEl && promptEl.parentNode) promptEl.parentNode.removeChild(promptEl);
    promptEl = null;
  }

  function flashPrompt() {
    ensurePrompt();
    if (!promptEl) return;
    promptEl.style.background = "#c92a2a";
    setTimeout(function () {
      if (promptEl) promptEl.style.background = "#e8590c";
    }, 600);
  }

  // ------------------------------------------------------------------ socket
  function onMessage(event) {
    if (typeof event.data !== "string") return;
    var msg;
    try {
      msg = JSON.parse(event.data);
    } catch (err) {
      return;
    }
    if (!msg || typeof msg !== "object") return;
    state.received += 1;
    state.lastMessage = msg.t;
    if (msg.t === "hello") {
      state.clientId = msg.client_id;
      if (Array.isArray(msg.keys)) {
        var keys = {};
        msg.keys.forEach(function (k) {
          if (typeof k === "string") keys[k] = 1;
        });
        teleopKeys = keys;
      }
      showPrompt = msg.prompt !== false;
      state.cameraLocked = !!msg.camera_locked;
      setArmed(!!msg.armed);
      if (showPrompt) ensurePrompt();
      else hidePrompt();
      if (state.audioUnlocked) send({ t: "audio", unlocked: 1, state: state.audioState });
    } else if (msg.t === "arm") {
      setArmed(!!msg.armed);
    } else if (msg.t === "view") {
      var robot = typeof msg.robot === "number" && msg.robot >= 0 ? msg.robot : null;
      if (typeof msg.v === "number") onView(robot, msg.v);
    } else if (msg.t === "ready") {
      onReady(msg.v);
    } else if (msg.t === "dropped") {
      onDropped(msg.served);
    } else if (msg.t === "camera") {
      state.cameraLocked = !!msg.locked;
    } else if (msg.t === "chime") {
      var result = chime(msg.volume);
      send({ t: "chime_ack", played: result === "played" ? 1 : 0, id: msg.id });
    } else if (msg.t === "prompt") {
      showPrompt = !!msg.show;
      if (showPrompt) ensurePrompt();
      else hidePrompt();
    } else if (msg.t === "close") {
      shutdown();
    } else if (msg.t === "msg") {
      window.dispatchEvent(new CustomEvent("thrifty-bridge-message", { detail: msg.data }));
    }
  }

  function setArmed(armed) {
    if (state.armed && !armed) releaseHeld(true);
    state.armed = armed;
    if (document.body) document.body.dataset.thriftyArmed = armed ? "1" : "0";
  }

  function connect() {
    retryTimer = null;
    if (state.closed) return;
    var url = origin.replace(/^http/, "ws") + "/ws?token=" + encodeURIComponent(token);
    if (access) url += "&access=" + encodeURIComponent(access);
    if (seat) url += "&seat=" + encodeURIComponent(seat);
    try {
      ws = new WebSocket(url);
    } catch (err) {
      scheduleRetry();
      return;
    }
    ws.onopen = function () {
      state.connected = true;
      retryMs = 250;
    };
    ws.onmessage = onMessage;
    ws.onclose = function () {
      state.connected = false;
      ws = null;
      scheduleRetry();
    };
    ws.onerror = function () {};
  }

  function scheduleRetry() {
    if (state.closed || retryTimer !== null) return;
    retryTimer = setTimeout(connect, retryMs);
    retryMs = Math.min(retryMs * 2, 5000);
  }

  // ------------------------------------------------------------------ lifecycle
  var GESTURES = ["pointerdown", "mousedown", "pointerup", "touchend", "click"];

  function shutdown() {
    if (state.closed) return;
    state.closed = true;
    releaseHeld(false);
    window.removeEventListener("keydown", onKeyDown, true);
    window.removeEventListener("keyup", onKeyUp, true);
    window.removeEventListener("blur", onBlur);
    document.removeEventListener("visibilitychange", onVisibility);
    GESTURES.forEach(function (g) {
      window.removeEventListener(g, unlockAudio, true);
    });
    if (retryTimer !== null) clearTimeout(retryTimer);
    if (ws) {
      try {
        ws.close(1000, "bridge shut down");
      } catch (err) {
        /* already closing */
      }
    }
    ws = null;
    state.connected = false;
    hidePrompt();
    if (nowEl && nowEl.parentNode) nowEl.parentNode.removeChild(nowEl);
    nowEl = null;
  }

  window.addEventListener("keydown", onKeyDown, true);
  window.addEventListener("keyup", onKeyUp, true);
  window.addEventListener("blur", onBlur);
  document.addEventListener("visibilitychange", onVisibility);
  GESTURES.forEach(function (g) {
    window.addEventListener(g, unlockAudio, true);
  });

  // A UI action for Python (e.g. a Concentration card click from an inline onclick handler):
  // name is a short identifier, value a small integer or short string.
  function ui(name, value) {
    if (typeof name !== "string" || name.length > 32) return false;
    if (typeof value === "string" && value.length > 64) return false;
    return send({ t: "ui", n: name, v: value === undefined ? null : value });
  }

  window.__thriftyBridge = {
    token: token,
    state: state,
    chime: chime,
    ui: ui,
    shutdown: shutdown,
    isClosed: function () {
      return state.closed;
    },
    isTextEntry: isTextEntry,
  };

  connect();
})();

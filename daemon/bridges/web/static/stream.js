// The display's WebSocket: the daemon's messages (the wire protocol's JSON objects, docs/protocol.md) to the
// handlers by topic, the control requests and their replies, and reconnection when the web process goes away.

const RECONNECT_MS = [250, 500, 1000, 2000, 4000];

// The topic of a published message, by a key only its topic has; a reply has "ok".
export function topicOf(message) {
  if ("markerset" in message) return "description"; // which has "segments" too
  if ("joint_angles_deg" in message) return "pose";
  if ("labelled" in message) return "markers";
  if ("rate_hz" in message) return "status";
  if ("ok" in message) return "reply";
  return "calibration";
}

export class Stream {
  // handlers: {pose, markers, status, description, calibration, open, close}, each called with the message.
  constructor(url, handlers) {
    this.url = url;
    this.handlers = handlers;
    this.replies = [];
    this.attempt = 0;
    this.received = 0;
    this.lastAt = {};
    this.connect();
  }

  connect() {
    const ws = new WebSocket(this.url);
    this.ws = ws;
    ws.onopen = () => {
      this.attempt = 0;
      this.handlers.open?.();
    };
    ws.onmessage = (event) => {
      const message = JSON.parse(event.data);
      const topic = topicOf(message);
      this.received += 1;
      this.lastAt[topic] = performance.now();
      if (topic === "reply") this.replies.shift()?.(message);
      else this.handlers[topic]?.(message);
    };
    ws.onclose = () => {
      for (const resolve of this.replies.splice(0)) {
        resolve({ ok: false, error: { code: "failed", message: "the connection to mocapd web closed" } });
      }
      this.handlers.close?.();
      const delay = RECONNECT_MS[Math.min(this.attempt, RECONNECT_MS.length - 1)];
      this.attempt += 1;
      setTimeout(() => this.connect(), delay);
    };
  }

  get open() {
    return this.ws.readyState === WebSocket.OPEN;
  }

  // A control request {cmd, args, token}; resolves to the reply object. Replies come in the order of the requests.
  request(cmd, args, token) {
    return new Promise((resolve) => {
      if (!this.open) {
        resolve({ ok: false, error: { code: "failed", message: "not connected to mocapd web" } });
        return;
      }
      this.replies.push(resolve);
      this.ws.send(JSON.stringify({ cmd, args: args || {}, ...(token ? { token } : {}) }));
    });
  }
}

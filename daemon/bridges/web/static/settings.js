// The display's settings, kept in the page's URL (?joint=r_knee&angle=0&lo=55&hi=65&mode=live&charts=hip,knee,ankle
// &chart_angle=0&full=1&token=...), so that a display can be bookmarked as it is set up.

const DEFAULTS = { joint: "r_knee", angle: "0", mode: "live", lo: "", hi: "", charts: "hip,knee,ankle", chart_angle: "0",
  full: "" };

export function readSettings() {
  const params = new URLSearchParams(location.search);
  const out = {};
  for (const [key, value] of Object.entries(DEFAULTS)) out[key] = params.get(key) ?? value;
  out.token = params.get("token") || "";
  return out;
}

// Write the settings into the URL (without reloading the page or adding to its history).
export function writeSettings(settings) {
  const params = new URLSearchParams();
  for (const key of [...Object.keys(DEFAULTS), "token"]) {
    if (settings[key] !== "" && settings[key] !== undefined) params.set(key, settings[key]);
  }
  history.replaceState(null, "", `${location.pathname}?${params}`);
}

// The operator's controls (shown only when the page has a token): record start and stop, the static subject
// calibration, the live wand calibration and its coverage grid. Each is a control request relayed by mocapd web.

export class Controls {
  constructor(stream, token, elements) {
    this.stream = stream;
    this.token = token;
    this.el = elements;
    this.last = null;
    elements.root.hidden = false;
    elements.recordStart.onclick = () =>
      this.send("record-start", elements.recordName.value ? { name: elements.recordName.value } : {});
    elements.recordStop.onclick = () => this.send("record-stop", {});
    elements.subject.onclick = () => this.send("calibrate-subject", {});
    elements.wand.onclick = () => this.send("calibrate-wand", { seconds: Number(elements.wandSeconds.value) });
  }

  async send(cmd, args) {
    this.el.result.textContent = `${cmd}…`;
    let reply = await this.stream.request(cmd, args, this.token);
    let job = reply.ok ? reply.result?.job : null;
    while (job && job.state === "running") {
      this.el.result.textContent = `${cmd}: job ${job.id} running…`;
      await new Promise((resolve) => setTimeout(resolve, 500));
      reply = await this.stream.request("job", { id: job.id });
      job = reply.ok ? reply.result.job : null;
    }
    this.last = { cmd, reply };
    if (!reply.ok) {
      this.el.result.textContent = `${cmd}: ${reply.error.code}: ${reply.error.message}`;
      if (reply.error.code === "unauthorized") this.el.root.classList.add("refused");
    } else if (job) {
      this.el.result.textContent = `${cmd}: job ${job.id} ${job.state}` + (job.error ? `: ${job.error.message}` : "");
    } else {
      this.el.result.textContent = `${cmd}: ${JSON.stringify(reply.result)}`;
    }
    return reply;
  }

  // A calibration message: its phase, and each camera's coverage grid (counts of wand markers per cell).
  calibration(message) {
    this.el.result.textContent = `wand calibration ${message.run}: ${message.phase}, ${message.frames ?? 0} frame sets, `
      + `${(message.seconds_left ?? 0).toFixed(0)} s left` + (message.error ? `: ${message.error}` : "");
    const grids = Object.entries(message.cameras ?? {}).map(([id, camera]) => {
      const canvas = document.createElement("canvas");
      const cells = camera.cells;
      const size = 10;
      canvas.width = cells[0].length * size;
      canvas.height = cells.length * size;
      canvas.title = `${id}: ${(camera.coverage * 100).toFixed(0)} % covered`;
      const ctx = canvas.getContext("2d");
      cells.forEach((row, r) =>
        row.forEach((count, c) => {
          ctx.fillStyle = count ? `rgba(47, 191, 79, ${Math.min(1, 0.25 + count / 20)})` : "#222";
          ctx.fillRect(c * size, r * size, size - 1, size - 1);
        }),
      );
      return canvas;
    });
    this.el.coverage.replaceChildren(...grids);
  }
}

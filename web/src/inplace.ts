// The workspace's actions, in place (issue 38). Every POST form of the researcher's pages is
// sent with fetch and `Accept: application/json`, and the server answers it in JSON instead
// of a page: the answer is shown beside the button that sent it, a refusal beside the field
// it names (the inputs left exactly as entered), and the page's live parts are refreshed.
// Nothing navigates. Without JavaScript the same forms post and the server answers with the
// page (a refused form comes back on its section, its inputs as sent).
//
// The project page's sections (Overview, Crowd, Reward, Runs, Settings) are one document
// whose panes each have a URL: a tab shows its pane and pushes that URL, so reloading or
// sharing it opens the same pane, and the live feed keeps every pane current.

/** What a form's JSON answer may carry. */
interface Answer {
  /** What was done, in words. */
  message?: string;
  /** A refusal: why, naming the problem. */
  error?: string;
  /** The form field the refusal is about. */
  field?: string;
  /** A one-time secret to show (a new invite link). */
  link?: string;
  /** The project's settings version after a save (the settings form sends it back). */
  settings_version?: number;
}

/** Sends every POST form in place; `changed` is called after each accepted one. */
export function inPlaceForms(changed: () => void) {
  document.addEventListener("submit", (ev) => {
    const form = ev.target;
    if (!(form instanceof HTMLFormElement) || form.method.toLowerCase() !== "post") return;
    // Signing out leaves the page: that one navigates.
    if (form.dataset.navigate !== undefined) return;
    ev.preventDefault();
    void send(form, (ev as SubmitEvent).submitter, changed);
  });
}

async function send(form: HTMLFormElement, submitter: HTMLElement | null, changed: () => void) {
  const button = submitter instanceof HTMLButtonElement ? submitter : null;
  const data = new FormData(form, button ?? undefined);
  const body = form.enctype === "multipart/form-data" ? data : new URLSearchParams(data as unknown as Record<string, string>);
  const out = resultFor(form, button);
  clearErrors(form);
  out.className = "result muted";
  out.textContent = "sending…";
  if (button) button.disabled = true;
  form.setAttribute("aria-busy", "true");
  try {
    const res = await fetch(form.action, {
      method: "POST",
      body,
      credentials: "same-origin",
      headers: { accept: "application/json" },
    });
    const answer: Answer = await res.json().catch(() => ({ error: `${res.status} ${res.statusText}` }));
    if (!res.ok) {
      refused(form, out, answer.error ?? `${res.status} ${res.statusText}`, answer.field);
      return;
    }
    out.className = "result ok";
    out.textContent = answer.message ?? "done";
    if (answer.link) {
      const code = document.createElement("code");
      code.className = "secret";
      code.textContent = answer.link;
      out.append(" ", code);
    }
    const version = form.querySelector<HTMLInputElement>('input[name="version"]');
    if (version && answer.settings_version !== undefined) version.value = String(answer.settings_version);
    for (const f of form.querySelectorAll<HTMLInputElement>('input[type="file"]')) f.value = "";
    form.dispatchEvent(new CustomEvent("accepted", { bubbles: true, detail: answer }));
    changed();
  } catch (e) {
    refused(form, out, `not sent: ${e instanceof Error ? e.message : String(e)} (check the connection and try again)`);
  } finally {
    if (button) button.disabled = false;
    form.removeAttribute("aria-busy");
    document.body.dataset.actions = String(Number(document.body.dataset.actions ?? 0) + 1);
  }
}

/** Shows a refusal: in the form's result line, and beside the field it names; the form is
 * scrolled so that its top (the learner, the data) and the message are in view. */
function refused(form: HTMLFormElement, out: HTMLElement, message: string, field?: string) {
  const prefix = form.dataset.refused ?? "";
  // A refused form is being worked on: its choices stay as they are when the feed re-renders
  // them (the run form's data select would otherwise follow the newest relabel).
  for (const sel of form.querySelectorAll<HTMLSelectElement>("select[data-part]")) sel.dataset.touched = "1";
  out.className = "result error";
  out.setAttribute("role", "alert");
  out.textContent = prefix + message;
  const input = field ? form.querySelector<HTMLElement>(`[name="${CSS.escape(field)}"]`) : null;
  if (input) {
    input.setAttribute("aria-invalid", "true");
    const note = document.createElement("span");
    note.className = "field-error error";
    note.textContent = message;
    input.after(note);
    // A field inside a closed config section: open it, so the field is seen.
    input.closest("details")?.setAttribute("open", "");
  }
  const top = form.dataset.top ? document.getElementById(form.dataset.top) : null;
  if (top) {
    top.className = "error";
    top.textContent = prefix + message;
    top.hidden = false;
  }
  (top ?? out).scrollIntoView({ block: "nearest" });
  if (form.offsetHeight < window.innerHeight) form.scrollIntoView({ block: "nearest" });
}

function clearErrors(form: HTMLFormElement) {
  for (const n of form.querySelectorAll(".field-error")) n.remove();
  for (const i of form.querySelectorAll("[aria-invalid]")) i.removeAttribute("aria-invalid");
  const top = form.dataset.top ? document.getElementById(form.dataset.top) : null;
  if (top) top.hidden = true;
}

/** The result line of a form: after the button that sent it (one per form, reused). */
function resultFor(form: HTMLFormElement, button: HTMLElement | null): HTMLElement {
  let out = form.querySelector<HTMLElement>("output.result");
  if (!out) {
    out = document.createElement("output");
    out.setAttribute("aria-live", "polite");
    // Outside any part of the form that the live feed re-renders (the relabel form's choices).
    const part = button?.closest<HTMLElement>("[data-part]");
    const anchor = part && form.contains(part) ? part : button;
    if (anchor) anchor.after(out);
    else form.append(out);
  }
  return out;
}

/** The project page's tabs: each shows its pane and pushes its URL; back and forward follow. */
export function sectionTabs() {
  const tabs = [...document.querySelectorAll<HTMLAnchorElement>("a[data-tab]")];
  if (!tabs.length) return;
  const show = (name: string) => {
    for (const pane of document.querySelectorAll<HTMLElement>("[data-pane]")) pane.hidden = pane.dataset.pane !== name;
    for (const t of tabs) t.setAttribute("aria-current", t.dataset.tab === name ? "page" : "false");
    document.body.dataset.section = name;
  };
  const fromPath = () => tabs.find((t) => new URL(t.href).pathname === location.pathname)?.dataset.tab;
  // The tabs, and links elsewhere on the page to a section ("settings" beside the reward rule).
  document.addEventListener("click", (ev) => {
    const t = ev.target instanceof Element ? ev.target.closest<HTMLAnchorElement>("a[data-tab], a[data-tab-link]") : null;
    if (!t || ev.ctrlKey || ev.metaKey || ev.shiftKey || ev.button !== 0) return;
    ev.preventDefault();
    if (new URL(t.href).pathname !== location.pathname) history.pushState(null, "", t.href);
    show(t.dataset.tab ?? t.dataset.tabLink!);
    window.scrollTo({ top: 0 });
  });
  window.addEventListener("popstate", () => {
    const name = fromPath();
    if (name) show(name);
  });
}

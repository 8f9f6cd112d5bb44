// The landing page: the demo studies' links, shown only for the demos this server has
// (`legibility serve --demo` creates them). A separate file: the CSP allows no inline script.

async function exists(slug) {
  try {
    const answer = await fetch(`/api/v1/studies/${slug}`, { headers: { Accept: "application/json" } });
    return answer.ok;
  } catch {
    return false;
  }
}

async function showDemos() {
  let any = false;
  for (const slug of ["demo-learning", "demo-judgement", "demo-plane"]) {
    if (await exists(slug)) {
      document.getElementById(slug).hidden = false;
      any = true;
    }
  }
  document.getElementById("demos").hidden = !any;
  document.body.dataset.demos = "checked"; // for the tests: both answers are in
}

showDemos();

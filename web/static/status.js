// What a job's status, phase, purpose and effort mean, in words a person can act on. Shared by
// the jobs list, the job page and the demonstrator's page, so all three say the same thing.
import { Doing, JobStatus, QueryKind } from "./vocabulary.js";

const pct = (x) => (x == null ? "—" : `${Math.round(100 * x)} %`);
const plural = (n, one, many = `${one}s`) => `${n} ${n === 1 ? one : many}`;

/** What the learner is doing, from a job's `stage` (its phase for programs). */
export function phaseWords(stage) {
  if (!stage || !stage.doing) return "";
  switch (stage.doing) {
    case Doing.ASKING:
      if (stage.kind === QueryKind.DEMONSTRATE) return "Waiting for a demonstration of the task.";
      if (stage.kind === QueryKind.ALTERNATIVE) return "Waiting for an answer: is there another way to do the task?";
      // a stored phase cut short at its column's width says no purpose
      return stage.purpose ? `Waiting for answers: ${purposeShort(stage.purpose)}.` : "Waiting for answers.";
    case Doing.TRAINING:
      return `Learning the reward from the demonstrations (iteration ${stage.iteration}); no questions meanwhile.`;
    case Doing.QUEUED:
      return "Queued: it starts in a moment.";
    case Doing.FINISHED:
      return `Finished: ${stage.reason}.`;
    default:
      return `${stage.doing[0].toUpperCase()}${stage.doing.slice(1)}.`;
  }
}

function purposeShort(purpose) {
  return {
    "task inference": "working out the task's rules, one sequence of regions at a time (L*)",
    "conjecture check": "checking its current guess of the task",
    "counterexample search": "looking for a sequence its guess of the task gets wrong",
    "asked again": "asking again where answers disagreed",
  }[purpose] || purpose;
}

/** Why a question is asked, for the demonstrator (from the query's `purpose` and `reason`). */
export function purposeWords(query) {
  switch (query.purpose) {
    case "task inference":
      return "The learner is working out the task's rules (L*): your answer settles this one sequence, and with it every longer one that starts with it.";
    case "conjecture check":
      return "The learner has a guess of the task and checks it on a sequence that its guess and its policy disagree on.";
    case "counterexample search":
      return "The learner's policy falls short of the target; it looks for a sequence its guess of the task gets wrong.";
    case "asked again":
      return "A person can slip, so before the learner relies on this answer it asks once more; the majority of your answers to it counts.";
    case "free demonstration":
      return "A demonstration is the learner's example of the task done: the reward network learns from it.";
    case "another way?":
      return "Before the learner settles on this understanding of the task, it asks whether the task can be done in a way it does not know: a policy only ever shows one way.";
    case "conformance test":
    case "conformance test (W-method)":
      return "The learner tests its understanding of the task beyond what its policy does: a way it thinks completes the task, or a sequence its understanding and a slightly bigger one would judge differently.";
    default:
      return query.purpose ? `Purpose: ${query.purpose}.` : "";
  }
}

/** "12 answers, 1 demonstration, 40 moves (key presses or taps) · about 1.2 min" from a job's `effort`. */
export function effortWords(e) {
  if (!e) return "";
  if (!e.answers && !e.demonstrations && !e.actions) return "nothing yet";
  return `${plural(e.answers, "answer")}, ${plural(e.demonstrations, "demonstration")}, ` +
    `${plural(e.actions, "move")} (key presses or taps) · about ${e.minutes_estimate} min of a person's time`;
}

/** What to do about a failure, from its reason. */
export function advice(reason, job = {}) {
  const r = (reason || "").toLowerCase();
  const tips = [];
  if (/did not settle|contradict/.test(r)) {
    tips.push("answer more carefully: some answers contradicted each other and asking again did not settle them; start a new job");
  }
  if (/iteration budget/.test(r)) {
    tips.push("start a new job with more iterations (Max iterations) or more training steps (Max training steps)");
  } else if (/no counterexample found/.test(r)) {
    tips.push("start a new job with more training steps (Max training steps); if the task in words below is not the task you meant, answer more carefully");
  }
  if (/no demonstrations/.test(r)) tips.push("give the free demonstration the job asks for first");
  if (/time budget|memory budget/.test(r)) {
    tips.push("a learning step ran out of time or memory: try a smaller map or fewer rollouts");
  }
  const kappa = job.params && job.params.kappa;
  if (/not above kappa/.test(r) && !tips.length) {
    tips.push("start a new job with more training steps (Max training steps)");
  }
  if (/not above kappa/.test(r) && kappa != null && kappa >= 1) {
    tips.push("set κ below 1 (a success ratio can never be above 1)");
  }
  if (job.method && job.method !== "atig-dirl" && /not above kappa/.test(r)) {
    tips.push("a baseline that does not learn the task's DFA often can't do a task with an order in it: compare with an ATIG-DIRL job");
  }
  if (!tips.length) tips.push("start a new job; if it fails the same way, give more training steps or answer more carefully");
  return `What next: ${tips.join("; or ")}.`;
}

/**
 * A job's status for a person: `tone` (ok, bad, wait, run, idle: the colour), `title`, `text`
 * (what happened, honestly: a failed job says why) and `next` (what to do).
 */
export function verdict(job) {
  const kappa = job.params && job.params.kappa != null ? job.params.kappa : null;
  const target = kappa == null ? "" : ` (the target is above ${pct(kappa)})`;
  switch (job.status) {
    case JobStatus.SUCCEEDED:
      return {
        tone: "ok", title: "Succeeded",
        text: `The learned policy completes the task in ${pct(job.success_ratio)} of its rollouts${target}.`,
        next: "What next: use the model (GET /api/jobs/{id}/model), or measure it on other maps (evaluations).",
      };
    case JobStatus.FAILED: {
      const reason = job.error || "no reason was given";
      return {
        tone: "bad", title: "Failed",
        text: `${reason[0].toUpperCase()}${reason.slice(1)}${/[.)]$/.test(reason) ? "" : "."}` +
          (job.success_ratio != null ? ` Final success ratio ${pct(job.success_ratio)}${target}.` : ""),
        next: advice(reason, job),
      };
    }
    case JobStatus.CANCELLED:
      return { tone: "idle", title: "Cancelled", text: "The job was cancelled.", next: "What next: start a new job to try again." };
    case JobStatus.WAITING:
      return { tone: "wait", title: "Waiting for the demonstrator", text: phaseWords(job.stage), next: "What next: open the demonstrator link and answer." };
    case JobStatus.RUNNING:
      return { tone: "run", title: "Running", text: phaseWords(job.stage), next: "Nothing to do: this page updates by itself." };
    default:
      return { tone: "idle", title: job.status ? `${job.status[0].toUpperCase()}${job.status.slice(1)}` : "", text: phaseWords(job.stage), next: "" };
  }
}

/** Whether a success ratio reaches the job's target (null when either is unknown). */
export function aboveTarget(job) {
  const kappa = job.params && job.params.kappa;
  if (job.success_ratio == null || kappa == null) return null;
  return job.success_ratio > kappa;
}

//! The task sentence l of each Meta-World v3 task (paper Sec. III: the
//! language description the VLE compares frames with), and which tasks are
//! the paper's evaluation tasks (Sec. V-A), kept out of VLE pretraining.

/// The paper's eight evaluation tasks.
pub const EVAL_TASKS: [&str; 8] =
    ["door-open-v3", "door-close-v3", "drawer-open-v3", "drawer-close-v3", "window-open-v3", "window-close-v3", "button-press-v3", "sweep-into-v3"];

/// Every Meta-World v3 task and its sentence.
pub const SENTENCES: [(&str, &str); 50] = [
    ("assembly-v3", "put the ring onto the peg"),
    ("basketball-v3", "dunk the ball into the basket"),
    ("bin-picking-v3", "pick the puck out of one bin and place it into the other bin"),
    ("box-close-v3", "put the lid on the box"),
    ("button-press-topdown-v3", "press the button from the top"),
    ("button-press-topdown-wall-v3", "press the button from the top behind the wall"),
    ("button-press-v3", "press the button"),
    ("button-press-wall-v3", "press the button behind the wall"),
    ("coffee-button-v3", "push the button on the coffee machine"),
    ("coffee-pull-v3", "pull the mug away from the coffee machine"),
    ("coffee-push-v3", "push the mug under the coffee machine"),
    ("dial-turn-v3", "turn the dial"),
    ("disassemble-v3", "pick the ring off the peg"),
    ("door-close-v3", "close the door"),
    ("door-lock-v3", "lock the door by turning the lock"),
    ("door-open-v3", "open the door"),
    ("door-unlock-v3", "unlock the door by turning the lock"),
    ("drawer-close-v3", "close the drawer"),
    ("drawer-open-v3", "open the drawer"),
    ("faucet-close-v3", "turn the faucet handle to close it"),
    ("faucet-open-v3", "turn the faucet handle to open it"),
    ("hammer-v3", "hammer the nail into the wall"),
    ("hand-insert-v3", "insert the gripper into the hole"),
    ("handle-press-side-v3", "press the handle down from the side"),
    ("handle-press-v3", "press the handle down"),
    ("handle-pull-side-v3", "pull the handle up from the side"),
    ("handle-pull-v3", "pull the handle up"),
    ("lever-pull-v3", "pull the lever up"),
    ("peg-insert-side-v3", "insert the peg into the hole from the side"),
    ("peg-unplug-side-v3", "unplug the peg from the side"),
    ("pick-out-of-hole-v3", "pick the puck out of the hole"),
    ("pick-place-v3", "pick up the puck and place it at the goal"),
    ("pick-place-wall-v3", "pick up the puck and place it behind the wall"),
    ("plate-slide-back-side-v3", "slide the plate back from the side"),
    ("plate-slide-back-v3", "slide the plate back"),
    ("plate-slide-side-v3", "slide the plate into the goal from the side"),
    ("plate-slide-v3", "slide the plate into the goal"),
    ("push-back-v3", "push the puck back to the goal"),
    ("push-v3", "push the puck to the goal"),
    ("push-wall-v3", "push the puck past the wall to the goal"),
    ("reach-v3", "reach the goal position"),
    ("reach-wall-v3", "reach the goal position past the wall"),
    ("shelf-place-v3", "place the puck on the shelf"),
    ("soccer-v3", "kick the ball into the goal"),
    ("stick-pull-v3", "pull the thermos with the stick"),
    ("stick-push-v3", "push the thermos with the stick"),
    ("sweep-into-v3", "sweep the puck into the hole"),
    ("sweep-v3", "sweep the puck off the table"),
    ("window-close-v3", "slide the window closed"),
    ("window-open-v3", "slide the window open"),
];

/// The sentence of `task`, if Meta-World has the task.
pub fn sentence(task: &str) -> Option<&'static str> {
    SENTENCES.iter().find(|(t, _)| *t == task).map(|(_, s)| *s)
}

/// The sentence a run's VLE and oracles take as the task's goal:
/// `instruction` when set (`vle.instruction`), else the task's sentence.
pub fn goal(instruction: &str, task: &str) -> Option<String> {
    if instruction.is_empty() {
        sentence(task).map(str::to_string)
    } else {
        Some(instruction.to_string())
    }
}

/// The tasks VLE pretraining may use: all but the evaluation tasks.
pub fn pretraining_tasks() -> Vec<&'static str> {
    SENTENCES.iter().map(|(t, _)| *t).filter(|t| !EVAL_TASKS.contains(t)).collect()
}

/// Eight pretraining tasks held out to choose pretraining settings on tasks
/// the model has not seen, without looking at the evaluation tasks: every
/// fifth of [`pretraining_tasks`] from the third on (a fixed rule).
pub fn validation_tasks() -> Vec<&'static str> {
    pretraining_tasks().into_iter().skip(2).step_by(5).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_eval_task_has_a_sentence_and_none_is_pretrained_on() {
        for t in EVAL_TASKS {
            assert!(sentence(t).is_some(), "{t}");
        }
        let pre = pretraining_tasks();
        assert_eq!(pre.len(), 42);
        assert!(pre.iter().all(|t| !EVAL_TASKS.contains(t)));
        let val = validation_tasks();
        assert_eq!(val.len(), 8);
        assert!(val.iter().all(|t| pre.contains(t)));
        let mut names: Vec<_> = SENTENCES.iter().map(|(t, _)| *t).collect();
        names.dedup();
        assert_eq!(names.len(), 50, "sorted and unique");
    }
}

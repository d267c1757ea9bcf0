"""Prints the Markdown table of every suite task, its instruction, modes and variants.

The README's task table is this script's output:  python scripts/task_table.py
"""

from torchrl_extoken.envs import SUITES, get_suite


def main() -> None:
    print("| suite | id | task | instruction | modes | init-state variants |")
    print("|---|---|---|---|---|---|")
    for name in SUITES:
        suite = get_suite(name)
        for i, task in enumerate(suite.tasks):
            modes = "<br>".join(f"`{m}`: {task.mode_docs[m]}" for m in task.modes)
            print(f"| {name} | {i} | `{task.name}` | {task.instruction} | {modes} | "
                  f"{', '.join(task.variants)} |")


if __name__ == "__main__":
    main()

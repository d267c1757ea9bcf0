"""Prints the Markdown tables (docs/GUIDE.md) of task families and of every suite task.

    python scripts/task_table.py
"""

from torchrl_extoken.envs import SUITES, get_suite


def main() -> None:
    families = {}
    for name in SUITES:
        for task in get_suite(name).tasks:
            families.setdefault(type(task).__name__, task)
    print("| family | modes | init-state variants |")
    print("|---|---|---|")
    for family, task in families.items():
        modes = "<br>".join(f"`{m}`: {task.mode_docs[m]}" for m in task.modes)
        print(f"| `{family}` | {modes} | {', '.join(task.variants)} |")
    print()
    print("| suite | id | task | instruction | family |")
    print("|---|---|---|---|---|")
    for name in SUITES:
        for i, task in enumerate(get_suite(name).tasks):
            print(f"| {name} | {i} | `{task.name}` | {task.instruction} | `{type(task).__name__}` |")


if __name__ == "__main__":
    main()

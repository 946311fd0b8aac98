"""Range checks shared by the model configs."""


def refuse_invalid(config, checks):
    """Raise ValueError listing every message whose condition does not hold.

    checks: (holds, message) pairs, evaluated by the caller.
    """
    problems = [message for holds, message in checks if not holds]
    if problems:
        raise ValueError(f"{'; '.join(problems)} (got {config})")
